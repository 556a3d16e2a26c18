"""The foundation of hdd-hil: what every layer above shares and which imports nothing of them.

* :mod:`hdd_core.errors`: ``UserError`` and the exit codes;
* :mod:`hdd_core.config`: TOML data files with units, strict keys, one-line errors;
* :mod:`hdd_core.limits`: the bounds of command-line values (argparse types);
* :mod:`hdd_core.ops`: numeric operations shared by the float and the batch code;
* :mod:`hdd_core.rt`: process real-time helpers (pinning, SCHED_FIFO, the waiter, statistics);
* :mod:`hdd_core.floor`: the machine's timing floor;
* :mod:`hdd_core.output`: JSON output.

Layers (README "Layout"; ``tests/test_layers.py`` asserts every import points down):
hdd_core < bridge < rt_plant, rt_controller < telemetry < the node process mains
(``python -m rt_plant`` / ``rt_controller`` / ``telemetry``) < hdd_hil (command line, launcher, replay).
"""
