"""telemetry: zenoh publishing out of the servo processes, rerun recording, review.

* :mod:`telemetry.layout`: the versioned binary block layout and key expressions;
* :mod:`telemetry.zenoh_session`: :func:`open_session`, the only way the project
  opens zenoh (multicast scouting off, loopback endpoints by default);
* :mod:`telemetry.publisher`: :class:`Publisher`, batched O(1) recording in the loop;
* :mod:`telemetry.recorder`: the recorder process (``hdd-hil record``,
  ``python -m telemetry``): zenoh -> rerun (.rrd, native or web viewer);
* :mod:`telemetry.viewer`: rerun processes and servers with analytics off, bound
  to 127.0.0.1;
* :mod:`telemetry.blueprint`: the rerun blueprint;
* :mod:`telemetry.review`: ``hdd-hil review``: indices and PES statistics
  recomputed from a recording;
* :mod:`telemetry.hooks`: ``publisher_factory`` hooks for the two-process runner;
* :mod:`telemetry.synthetic`: the simulation published as the two nodes would
  (tests, benchmarks, demos).

Importing this package imports neither zenoh nor rerun.
"""
from __future__ import annotations

from .publisher import GroupWriter, Publisher, default_block
from .zenoh_session import DEFAULT_PORT, close_session, make_config, open_session

__all__ = ["Publisher", "GroupWriter", "default_block", "open_session", "close_session", "make_config",
           "DEFAULT_PORT"]
