"""rt_plant: what runs in the plant emulator process: plant models, disturbances, stepping."""
