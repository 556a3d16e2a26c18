"""What both processes of a run share above the plant model: the scenario (its file, the
plant it runs on, the disturbances, the trajectory the reference follows) and the rules a
run is judged by (the divergence limit the plant stops at, the verdict).

Below rt_plant's emulator and rt_controller (both import it), above rt_plant's model
(spec, disturbance); it imports nothing of either process (tests/test_layers.py).
"""
