"""The rerun blueprint of a recording, and the entity paths the recorder writes.

Entity paths (one scalar series per channel)::

    /hdd/<rig>/<node>/<group>/<channel>     e.g. /hdd/rig0/plant/plant/pes
    /hdd/<rig>/derived/nm/pes|rro|nrro       PES and runouts in nanometres (display copies)
    /hdd/<rig>/derived/pes_band/upper|lower  +/-10 % of the track pitch, nm, beside PES
    /hdd/<rig>/derived/hist/<node>/<channel> timing histograms (BarChart, microseconds)
    /hdd/<rig>/events                        text log: gaps, mode switches, miss bursts,
                                             faults, stream start / end
    /hdd/<rig>/meta/<node>/<group>           static TextDocument: the stream's START document

Timelines: ``servo_time`` (duration, ``k * period`` seconds) and ``sample`` (the
sample index ``k``).  Layout: one tab per rig with PES and bands, runout,
reference vs position, current, theta^ estimates, timing series, timing
histograms and the event log.
"""
from __future__ import annotations

ROOT = "/hdd"
TIMING_HIST_CHANNELS = ("tick_lateness", "round_trip", "compute_time")
NODES = ("plant", "controller")


def signal_path(rig: str, node: str, group: str, channel: str) -> str:
    return f"{ROOT}/{rig}/{node}/{group}/{channel}"


def events_path(rig: str) -> str:
    return f"{ROOT}/{rig}/events"


def band_path(rig: str, which: str) -> str:
    return f"{ROOT}/{rig}/derived/pes_band/{which}"


def nm_path(rig: str, channel: str) -> str:
    return f"{ROOT}/{rig}/derived/nm/{channel}"


NM_CHANNELS = ("pes", "rro", "nrro")


def hist_path(rig: str, node: str, channel: str) -> str:
    return f"{ROOT}/{rig}/derived/hist/{node}/{channel}"


def meta_path(rig: str, node: str, group: str) -> str:
    return f"{ROOT}/{rig}/meta/{node}/{group}"


#: static styling of the series: channel -> (display name, RGBA)
STYLE = {
    "pes": ("PES", (230, 80, 60, 255)),
    "rro": ("RRO", (70, 130, 230, 255)),
    "nrro": ("NRRO", (240, 170, 40, 255)),
    "true_position": ("true position", (120, 120, 120, 255)),
    "measured_position": ("measured position", (40, 160, 90, 255)),
    "reference": ("reference", (230, 80, 60, 255)),
    "target": ("target", (150, 90, 200, 255)),
    "disturbance": ("disturbance", (160, 110, 60, 255)),
    "current": ("current command", (60, 120, 220, 255)),
    "theta_hat_0": ("theta^0", (230, 80, 60, 255)),
    "theta_hat_1": ("theta^1", (70, 130, 230, 255)),
    "theta_hat_2": ("theta^2", (40, 160, 90, 255)),
    "theta_hat_3": ("theta^3", (240, 170, 40, 255)),
    "tick_lateness": ("tick lateness", (230, 80, 60, 255)),
    "round_trip": ("round trip", (70, 130, 230, 255)),
    "compute_time": ("compute time", (40, 160, 90, 255)),
    "deadline_misses": ("deadline misses", (120, 120, 120, 255)),
}
BAND_COLOR = (150, 150, 150, 160)


def rig_container(rig: str):
    import rerun.blueprint as rrb

    r = f"{ROOT}/{rig}"
    pes = rrb.TimeSeriesView(name="PES [nm] (+/-10 % track pitch)", origin=r,
                             contents=[f"{r}/derived/nm/pes", f"{r}/derived/pes_band/**"])
    runout = rrb.TimeSeriesView(name="runout [nm]", origin=r,
                                contents=[f"{r}/derived/nm/rro", f"{r}/derived/nm/nrro"])
    pos = rrb.TimeSeriesView(name="reference vs position", origin=r,
                             contents=[f"{r}/plant/plant/reference", f"{r}/plant/plant/measured_position",
                                       f"{r}/plant/plant/true_position", f"{r}/plant/plant/target"])
    cur = rrb.TimeSeriesView(name="current", origin=r, contents=[f"{r}/controller/controller/current"])
    theta = rrb.TimeSeriesView(name="theta^ estimates", origin=r,
                               contents=[f"{r}/controller/controller/theta_hat_{i}" for i in range(4)])
    timing = rrb.TimeSeriesView(name="timing [s]", origin=r,
                                contents=[f"{r}/{node}/timing/{ch}" for node in NODES
                                          for ch in TIMING_HIST_CHANNELS])
    hist = rrb.BarChartView(name="timing histograms [us]", origin=f"{r}/derived/hist",
                            contents=f"{r}/derived/hist/**")
    events = rrb.TextLogView(name="events", origin=f"{r}/events", contents=f"{r}/events/**")
    return rrb.Vertical(
        rrb.Horizontal(pes, runout),
        rrb.Horizontal(pos, cur),
        rrb.Horizontal(theta, timing, hist),
        events,
        row_shares=[3, 2, 2, 1.2],
        name=rig,
    )


def make_blueprint(rigs):
    """The blueprint for the given rig names (one tab each)."""
    import rerun.blueprint as rrb

    rigs = list(rigs) or ["rig0"]
    body = rig_container(rigs[0]) if len(rigs) == 1 else rrb.Tabs(*[rig_container(r) for r in rigs])
    return rrb.Blueprint(body, rrb.TimePanel(timeline="servo_time"), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), collapse_panels=False)
