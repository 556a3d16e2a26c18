"""hdd-hil: command line, shared configuration loading and process helpers."""
