r"""Physical CAN wire model: the bits each servo frame puts on a real bus, and the time.

The bit string of a data frame is built from its real identifier and payload, its real
CRC is computed, and stuff bits are inserted where the transmitter would insert them
(ISO 11898-1:2015).  Nothing is estimated: the count of stuff bits is that of the frame.

Classic CAN (11-bit identifier; 29-bit in brackets)::

    SOF | ID[10:0] | RTR | IDE | r0 [29-bit: SOF | ID[28:18] | SRR | IDE | ID[17:0] | RTR | r1 | r0]
        | DLC[3:0] | DATA | CRC[14:0]
    \___________________ stuffed: after 5 equal bits one of the opposite value ________/
        | CRC del | ACK slot | ACK del | EOF x 7 | IFS x 3

    CRC-15 (x^15+x^14+x^10+x^8+x^7+x^4+x^3+1, init 0) over SOF .. DATA, unstuffed.
    A stuff bit after the last CRC bit is sent too (the stuffed region ends with the CRC).

CAN FD (ISO; "FDF" recessive)::

    SOF | ID[10:0] | RRS | IDE | FDF | res [29-bit: ... ID[17:0] | RRS | FDF | res] | BRS | ESI | DLC | DATA
    \_____________ dynamic stuffing, as classic, but never after the last DATA bit ______________/
        | FSB SC[2:0] P FSB CRC CRC CRC CRC FSB ... | CRC del | ACK slot | ACK del | EOF x 7 | IFS x 3
          \__ fixed stuff bits (FSB, the complement of the bit before): one before the stuff
              count, then one after every 4 bits: 6 with CRC-17, 7 with CRC-21 __/

    SC = number of dynamic stuff bits mod 8, Gray coded, P = its even parity.
    CRC-17 (0x1685B) for up to 16 data bytes, CRC-21 (0x102899) above, initial value with
    the top bit set (ISO CAN FD), over SOF .. DATA *with* the dynamic stuff bits, then SC
    and P (the fixed stuff bits are not in the CRC).

Time on the wire.  Classic: bits / bit rate.  CAN FD with bit-rate switching: the
arbitration phase (SOF .. BRS) and ACK .. IFS at the nominal rate, ESI .. CRC delimiter
at the data rate.  The switch happens at the sample point of BRS and back at the sample
point of the CRC delimiter, so BRS lasts ``sp_n t_n + (1 - sp_d) t_d`` and the delimiter
``sp_d t_d + (1 - sp_n) t_n``: together exactly one nominal and one data bit.  The frame
time therefore does not depend on the sample points; counting BRS as a nominal bit and
the CRC delimiter as a data bit is exact.  Bit rates come from python-can's
:class:`can.BitTiming` / :class:`can.BitTimingFd` (which also validates them).

Bit counts include the 3-bit interframe space, as can-utils' ``canbusload`` counts them:
an 11-bit classic frame with 8 data bytes is 111 bits unstuffed and at most 135 stuffed
(worst case: one stuff bit per 4 bits after the first 5, ``floor((34 + 8n - 1) / 4)``;
Davis et al., "CAN schedulability analysis: refuted, revisited and revised", 2007).

Arbitration: when two nodes start together, the frame whose arbitration field (ID,
RTR/RRS, IDE, ...) has the first dominant (0) bit where they differ wins (the lower
identifier); the loser stops sending and starts again after the winner's frame and IFS.

The frames modelled are those :mod:`bridge.codec` encodes (:func:`codec_frames`), of
whatever length the codec produces; a payload that is not a valid CAN FD length is
padded with zero bytes to the next one (as SocketCAN drivers do).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from hdd_core.errors import UserError

from . import codec

# --- CRCs ------------------------------------------------------------------------
#: (width, polynomial without the top term, initial value)
CRC15 = (15, 0x4599, 0)
CRC17 = (17, 0x1685B, 1 << 16)
CRC21 = (21, 0x102899, 1 << 20)

#: CAN FD payload lengths by DLC 0..15
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: SC[2:0] Gray coded and its parity P, by stuff count mod 8 (ISO 11898-1:2015, 10.4.2.6)
_GRAY_PARITY = ("0000", "0011", "0110", "0101", "1100", "1111", "1010", "1001")
#: CRC delimiter, ACK slot (acknowledged: a receiver drives it dominant), ACK delimiter, EOF, IFS
_TRAILER = "1" + "0" + "1" + "1" * 7 + "1" * 3
TRAILER_BITS = len(_TRAILER)          # 13
IFS_BITS = 3
#: ISO 11898-1: classic CAN runs at up to 1 Mbit/s; so does the CAN FD arbitration phase here
MAX_NOMINAL_BITRATE = 1_000_000
#: CAN controller clocks tried, in this order, when none is given (80 MHz: CiA 601-3's recommendation)
F_CLOCKS = (80_000_000, 40_000_000, 20_000_000, 16_000_000, 24_000_000, 8_000_000)
#: sample point used to build the python-can bit timing (it does not change a frame's time)
SAMPLE_POINT_PCT = 80.0


def _crc_table(width: int, poly: int) -> tuple[int, ...]:
    top, mask, table = 1 << (width - 1), (1 << width) - 1, []
    for byte in range(256):
        reg = byte << (width - 8)
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
        table.append(reg)
    return tuple(table)


_TABLES: dict[tuple[int, int], tuple[int, ...]] = {}


def crc(bits: str, spec: tuple[int, int, int] = CRC15) -> int:
    """The CRC of a bit string (MSB first, no reflection, no final XOR), as CAN computes
    it: the register shifted one bit at a time, XOR ``poly`` when the bit shifted out
    differs from the message bit (done here 8 bits at a time with a table)."""
    width, poly, reg = spec
    table = _TABLES.get((width, poly))
    if table is None:
        table = _TABLES[(width, poly)] = _crc_table(width, poly)
    mask = (1 << width) - 1
    shift = width - 8
    whole = len(bits) - len(bits) % 8
    for i in range(0, whole, 8):
        reg = ((reg << 8) & mask) ^ table[((reg >> shift) ^ int(bits[i:i + 8], 2)) & 0xFF]
    top = 1 << (width - 1)
    for b in bits[whole:]:
        fb = (reg & top) != 0
        reg = (reg << 1) & mask
        if fb != (b == "1"):
            reg ^= poly
    return reg


def stuff(bits: str, *, after_last: bool = True) -> tuple[str, int]:
    """Insert a stuff bit (the complement) after every 5 equal bits; the stuff bit counts
    in the next run.  ``after_last=False``: no stuff bit after the last bit (CAN FD's data
    field, where the first fixed stuff bit takes its place).  Returns (bits, stuff count)."""
    out = bits
    i = n = 0
    while True:
        j0, j1 = out.find("00000", i), out.find("11111", i)
        j = j1 if j0 < 0 else j0 if j1 < 0 else min(j0, j1)
        if j < 0:
            return out, n
        at = j + 5
        if at == len(out) and not after_last:
            return out, n
        out = out[:at] + ("1" if out[j] == "0" else "0") + out[at:]
        i = at              # the stuff bit starts the next run
        n += 1


def _bits(value: int, width: int) -> str:
    return format(value, f"0{width}b")


def fd_dlc(length: int) -> int:
    """The CAN FD DLC of ``length`` bytes; ValueError when no DLC has that length."""
    try:
        return FD_LENGTHS.index(length)
    except ValueError:
        raise ValueError(f"{length} bytes is not a CAN FD payload length ({', '.join(map(str, FD_LENGTHS))})") from None


def fd_padded(length: int) -> int:
    """The CAN FD payload length that carries ``length`` bytes (the next valid one)."""
    for n in FD_LENGTHS:
        if n >= length:
            return n
    raise ValueError(f"{length} bytes do not fit a CAN FD frame (64 at most)")


def arbitration_field(arbitration_id: int, *, extended: bool = False, remote: bool = False) -> str:
    """The bits two frames arbitrate on: ID, SRR/IDE and the extension, RTR (RRS in CAN FD,
    always dominant), and IDE for an 11-bit frame."""
    r = "1" if remote else "0"
    if extended:
        if not 0 <= arbitration_id < 1 << 29:
            raise ValueError(f"29-bit identifier {arbitration_id:#x} out of range")
        return _bits(arbitration_id >> 18, 11) + "11" + _bits(arbitration_id & 0x3FFFF, 18) + r
    if not 0 <= arbitration_id < 1 << 11:
        raise ValueError(f"11-bit identifier {arbitration_id:#x} out of range")
    return _bits(arbitration_id, 11) + r + "0"


@dataclass(frozen=True)
class FrameBits:
    """One frame as it is sent, SOF to the end of the interframe space.

    ``bits``: the bus levels, ``"0"`` dominant, ``"1"`` recessive (ACK slot acknowledged).
    ``stuffed_end``: bits before it are the stuff-protected region (SOF .. CRC, with the
    fixed-stuffed CRC field in CAN FD): no 6 equal bits in a row there.
    ``nominal_bits`` + ``data_bits`` = ``total`` (CAN FD with BRS: BRS counted nominal, the
    CRC delimiter data; without BRS and in classic CAN everything is nominal).
    """

    arbitration_id: int
    extended: bool
    fd: bool
    brs: bool
    dlc: int
    data: bytes
    bits: str
    stuffed_end: int
    stuff_bits: int           #: dynamic stuff bits (content dependent)
    fixed_stuff_bits: int     #: CAN FD's fixed stuff bits in the CRC field (0 in classic)
    crc: int
    crc_width: int
    nominal_bits: int
    data_bits: int
    remote: bool = False

    @property
    def total(self) -> int:
        return len(self.bits)

    @property
    def unstuffed(self) -> int:
        """Bits without any stuff bit (dynamic or fixed)."""
        return len(self.bits) - self.stuff_bits - self.fixed_stuff_bits

    def time_s(self, nominal_bitrate: float, data_bitrate: float | None = None) -> float:
        """Seconds on the wire, IFS included."""
        return self.nominal_bits / nominal_bitrate + self.data_bits / (data_bitrate or nominal_bitrate)


def classic_frame(arbitration_id: int, data: bytes = b"", *, extended: bool = False,
                  remote: bool = False, dlc: int | None = None) -> FrameBits:
    """The bits of a classic CAN data (or remote) frame."""
    data = bytes(data)
    if remote:
        dlc = len(data) if dlc is None else dlc
        data = b""
    else:
        if len(data) > 8:
            raise ValueError(f"{len(data)} data bytes do not fit a classic CAN frame (8 at most)")
        dlc = len(data)
    if not 0 <= dlc <= 15:
        raise ValueError(f"DLC {dlc} out of range")
    arb = arbitration_field(arbitration_id, extended=extended, remote=remote)
    control = ("00" if extended else "0") + _bits(dlc, 4)     # r1 r0 / r0 (the 11-bit IDE is in arb)
    payload = "".join(_bits(b, 8) for b in data)
    head = "0" + arb + control + payload                      # SOF .. DATA
    c = crc(head, CRC15)
    region, n = stuff(head + _bits(c, 15), after_last=True)
    bits = region + _TRAILER
    return FrameBits(arbitration_id, extended, False, False, dlc, data, bits, len(region), n, 0, c, 15,
                     len(bits), 0, remote)


def fd_frame(arbitration_id: int, data: bytes = b"", *, extended: bool = False, brs: bool = True,
             esi: bool = False) -> FrameBits:
    """The bits of an ISO CAN FD data frame (``data`` of a valid CAN FD length)."""
    data = bytes(data)
    dlc = fd_dlc(len(data))
    arb = arbitration_field(arbitration_id, extended=extended)   # RRS dominant
    control = "10" + ("1" if brs else "0") + ("1" if esi else "0") + _bits(dlc, 4)  # FDF res BRS ESI DLC
    payload = "".join(_bits(b, 8) for b in data)
    head = "0" + arb + control + payload
    dyn, n = stuff(head, after_last=False)
    # index of the BRS bit in the stuffed stream: count through the unstuffed position
    brs_at = len("0" + arb) + 2
    spec = CRC21 if len(data) > 16 else CRC17
    scp = _GRAY_PARITY[n % 8]
    c = crc(dyn + scp, spec)
    body = scp + _bits(c, spec[0])
    field_bits = []
    prev = dyn[-1]
    for i, b in enumerate(body):
        if i % 4 == 0:                        # a fixed stuff bit before bits 0, 4, 8, ...
            prev = "1" if prev == "0" else "0"
            field_bits.append(prev)
        field_bits.append(b)
        prev = b
    crc_field = "".join(field_bits)
    fixed = len(crc_field) - len(body)
    region = dyn + crc_field
    bits = region + _TRAILER
    if brs:
        nominal = _stuffed_index(head, brs_at) + 1 + (TRAILER_BITS - 1)   # SOF..BRS, then ACK..IFS
    else:
        nominal = len(bits)
    return FrameBits(arbitration_id, extended, True, brs, dlc, data, bits, len(region), n, fixed, c, spec[0],
                     nominal, len(bits) - nominal)


def _stuffed_index(head: str, i: int) -> int:
    """Index in the stuffed stream of unstuffed bit ``i`` of ``head``."""
    return len(stuff(head[: i + 1], after_last=False)[0]) - 1


def frame_bits(msg: can.Message) -> FrameBits:
    """The bits of a python-can :class:`can.Message` on the wire (classic or CAN FD)."""
    if msg.is_error_frame:
        raise ValueError("an error frame has no data-frame layout")
    if msg.is_fd:
        if msg.is_remote_frame:
            raise ValueError("CAN FD has no remote frames")
        return fd_frame(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id,
                        brs=msg.bitrate_switch, esi=msg.error_state_indicator)
    return classic_frame(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id,
                         remote=msg.is_remote_frame, dlc=msg.dlc)


# --- bounds ---------------------------------------------------------------------------
def unstuffed_bits(length: int, *, fd: bool = False, extended: bool = False) -> int:
    """Bits of a data frame with ``length`` payload bytes and no stuff bit at all, IFS included
    (classic 11-bit: 47 + 8n; 29-bit: 67 + 8n)."""
    if fd:
        head = (41 if extended else 22) + 8 * length
        return head + 4 + (21 if length > 16 else 17) + TRAILER_BITS
    return (39 if extended else 19) + 8 * length + 15 + TRAILER_BITS


def fixed_stuff_bits(length: int) -> int:
    """CAN FD's fixed stuff bits: ceil((4 + CRC width) / 4) = 6 (CRC-17) or 7 (CRC-21)."""
    return 7 if length > 16 else 6


def worst_stuff_bits(length: int, *, fd: bool = False, extended: bool = False) -> int:
    """The most dynamic stuff bits any content can need: over a stuffed region of L bits,
    one after the first 5 and then one per 4, ``floor((L - 1) / 4)``; CAN FD sends none
    after the last data bit, ``floor((L - 2) / 4)``."""
    if fd:
        L = (41 if extended else 22) + 8 * length
        return (L - 2) // 4
    L = (39 if extended else 19) + 8 * length + 15
    return (L - 1) // 4


def worst_bits(length: int, *, fd: bool = False, extended: bool = False) -> int:
    """The longest a data frame of ``length`` bytes can be (classic 11-bit: 55 + 10n)."""
    return (unstuffed_bits(length, fd=fd, extended=extended) + (fixed_stuff_bits(length) if fd else 0)
            + worst_stuff_bits(length, fd=fd, extended=extended))


def worst_split(length: int, *, extended: bool = False, brs: bool = True) -> tuple[int, int]:
    """(nominal, data) bits of the longest CAN FD frame of ``length`` bytes, for the longest
    time: the worst-case stuff bits placed where they cost most, in the arbitration phase
    (SOF .. BRS) as far as it can hold them (after its bits 5, 9, ... before BRS:
    ``floor((H - 2) / 4)`` for H bits SOF .. BRS), the rest in the data phase."""
    total = worst_bits(length, fd=True, extended=extended)
    if not brs:
        return total, 0
    head = 36 if extended else 17            # SOF .. BRS: 1 + 11 (+ SRR, IDE, 18) + RRS (+ IDE) + FDF, res, BRS
    nominal = head + (head - 2) // 4 + TRAILER_BITS - 1
    return nominal, total - nominal


# --- the wire -------------------------------------------------------------------------
@dataclass(frozen=True)
class Wire:
    """A CAN bus: classic (``kind="can"``) or CAN FD, with its python-can bit timing."""

    kind: str
    timing: Any                  #: can.BitTiming (classic) or can.BitTimingFd
    #: the bit rates asked for (python-can accepts a timing within 1/256 of them; the
    #: model uses the timing's own rates, those a controller with that clock sends at)
    requested: tuple[int, ...] = ()

    @property
    def fd(self) -> bool:
        return self.kind == "canfd"

    @property
    def nominal_bitrate(self) -> float:
        """Bit/s of the arbitration phase (classic: of the whole frame): f_clock / (BRP x NBT)."""
        t = self.timing
        return t.f_clock / (t.nom_brp * t.nbt) if self.fd else t.f_clock / (t.brp * t.nbt)

    @property
    def data_bitrate(self) -> float:
        t = self.timing
        return t.f_clock / (t.data_brp * t.dbt) if self.fd else self.nominal_bitrate

    @property
    def brs(self) -> bool:
        """Bit-rate switching (CAN FD with a data rate above the nominal one)."""
        return self.fd and self.data_bitrate != self.nominal_bitrate

    @property
    def spec(self) -> str:
        rates = self.requested or ((self.nominal_bitrate, self.data_bitrate) if self.fd else (self.nominal_bitrate,))
        return ":".join([self.kind, *(f"{r:.0f}" for r in rates)])

    def describe(self) -> str:
        t = self.timing
        mhz = f"{t.f_clock / 1e6:g} MHz clock"
        if self.fd:
            text = (f"CAN FD, {_rate(self.nominal_bitrate)} arbitration / {_rate(self.data_bitrate)} data"
                    f"{'' if self.brs else ' (no bit-rate switch)'} (python-can BitTimingFd: {mhz}, "
                    f"nominal BRP {t.nom_brp} TSEG1 {t.nom_tseg1} TSEG2 {t.nom_tseg2}, "
                    f"data BRP {t.data_brp} TSEG1 {t.data_tseg1} TSEG2 {t.data_tseg2})")
        else:
            text = (f"classic CAN, {_rate(self.nominal_bitrate)} (python-can BitTiming: {mhz}, BRP {t.brp} "
                    f"TSEG1 {t.tseg1} TSEG2 {t.tseg2}, sample point {t.sample_point:g} %)")
        actual = (self.nominal_bitrate, self.data_bitrate) if self.fd else (self.nominal_bitrate,)
        if self.requested and any(abs(a - r) > 1e-9 * r for a, r in zip(actual, self.requested)):
            text += (f"; asked for {' / '.join(f'{r} bit/s' for r in self.requested)}: the nearest timing "
                     f"(python-can accepts 1/256 off) gives {' / '.join(f'{a:.0f} bit/s' for a in actual)}, "
                     "modelled at that")
        return text

    def timing_dict(self) -> dict:
        return {"f_clock": self.timing.f_clock, **{k: v for k, v in dict(self.timing).items() if k != "f_clock"}}

    def frame(self, arbitration_id: int, data: bytes, *, extended: bool = False) -> FrameBits:
        """The frame this bus sends for ``data`` (CAN FD: padded to a valid length, BRS when
        the data rate is higher)."""
        data = bytes(data)
        if self.fd:
            data = data.ljust(fd_padded(len(data)), b"\0")
            return fd_frame(arbitration_id, data, extended=extended, brs=self.brs)
        self.wire_length(len(data))
        return classic_frame(arbitration_id, data, extended=extended)

    def time_s(self, frame: FrameBits) -> float:
        return frame.time_s(self.nominal_bitrate, self.data_bitrate)

    def wire_length(self, length: int) -> int:
        """Payload bytes this bus sends for ``length`` bytes of data."""
        if self.fd:
            return fd_padded(length)
        if length > 8:
            raise ValueError(f"{length} data bytes do not fit a classic CAN frame (8 at most): use CAN FD")
        return length

    def worst_bits(self, length: int, *, extended: bool = False) -> int:
        return worst_bits(self.wire_length(length), fd=self.fd, extended=extended)

    def worst_time_s(self, length: int, *, extended: bool = False) -> float:
        n = self.wire_length(length)
        if not self.fd:
            return worst_bits(n, extended=extended) / self.nominal_bitrate
        nominal, data = worst_split(n, extended=extended, brs=self.brs)
        return nominal / self.nominal_bitrate + data / self.data_bitrate


def _rate(bps: float) -> str:
    return f"{bps / 1e6:.6g} Mbit/s" if bps >= 1e6 else f"{bps / 1e3:.6g} kbit/s"


def _timing(kind: str, nominal: int, data: int | None, f_clock: int | None) -> Any:
    clocks = (f_clock,) if f_clock else F_CLOCKS
    for clk in clocks:
        try:
            if kind == "can":
                return can.BitTiming.from_sample_point(f_clock=clk, bitrate=nominal, sample_point=SAMPLE_POINT_PCT)
            return can.BitTimingFd.from_sample_point(f_clock=clk, nom_bitrate=nominal,
                                                     nom_sample_point=SAMPLE_POINT_PCT, data_bitrate=data,
                                                     data_sample_point=SAMPLE_POINT_PCT)
        except (ValueError, OverflowError, ZeroDivisionError):   # no timing for it (an absurd rate or clock)
            continue
    return None


def wire_from_timing(timing: Any) -> Wire:
    """A :class:`Wire` from a python-can ``BitTiming`` (classic) or ``BitTimingFd``."""
    if isinstance(timing, can.BitTimingFd):
        return Wire("canfd", timing)
    if isinstance(timing, can.BitTiming):
        return Wire("can", timing)
    raise TypeError(f"expected can.BitTiming or can.BitTimingFd, got {type(timing).__name__}")


def parse_wire(text: str, *, f_clock: int | None = None) -> Wire:
    """``can:BITRATE`` or ``canfd:NOMINAL:DATA`` (bit/s) to a :class:`Wire`; the rates are
    checked by building python-can's bit timing for them (at ``f_clock`` or the first of
    :data:`F_CLOCKS` that has one).  :class:`UserError` naming the spec when it is wrong."""
    forms = "expected can:BITRATE or canfd:NOMINAL:DATA (bit/s), e.g. can:1000000 or canfd:1000000:8000000"

    def bad(why: str) -> UserError:
        return UserError(f"wire {text!r}: {why}")

    parts = text.strip().split(":")
    kind = parts[0]
    if kind not in ("can", "canfd") or len(parts) != (2 if kind == "can" else 3):
        raise bad(forms)
    rates = []
    for p in parts[1:]:
        if not p.isdigit() or int(p) <= 0:
            raise bad(f"bit rate {p!r} is not a positive whole number of bit/s; {forms}")
        rates.append(int(p))
    nominal, data = rates[0], (rates[1] if kind == "canfd" else None)
    if nominal > MAX_NOMINAL_BITRATE:
        raise bad(f"{'arbitration ' if kind == 'canfd' else ''}bit rate {nominal} above "
                  f"{MAX_NOMINAL_BITRATE} bit/s (ISO 11898-1)"
                  + ("; CAN FD's higher rate is the data rate: canfd:NOMINAL:DATA" if kind == "can" else ""))
    if data is not None and data < nominal:
        raise bad(f"data bit rate {data} below the arbitration rate {nominal}")
    if f_clock is not None and f_clock <= 0:
        raise bad(f"CAN clock {f_clock} Hz is not positive")
    timing = _timing(kind, nominal, data, f_clock)
    if timing is None:
        clocks = f"{f_clock / 1e6:g} MHz" if f_clock else "/".join(f"{c / 1e6:g}" for c in F_CLOCKS) + " MHz"
        raise bad(f"python-can finds no bit timing for these rates at a {clocks} CAN clock "
                  "(give the controller's clock, e.g. --f-clock)")
    return Wire(kind, timing, tuple(rates))


# --- the servo bus's frames, from the codec ----------------------------------------------------
@dataclass(frozen=True)
class MessageType:
    """A message of the servo bus: its name, id, how often it is sent, and how the codec
    encodes its k-th frame."""

    name: str
    arbitration_id: int
    encode: Callable[[int], bytes]
    per_period: bool            #: sent once per servo period (else at ``rate_hz``)
    rate_hz: float = 0.0        #: for the others: frames per second (0: on demand only)


def servo_messages(heartbeat_hz: float = 10.0, *, position_m: float = 0.0, current_a: float = 0.0
                   ) -> list[MessageType]:
    """Every message of the servo bus as :mod:`bridge.codec` encodes it (bus v2, E2E: a
    ServoCodec with the default data ID; the CRC and the alive counter make the bits of
    each frame real).  The servo pair carries sample k (``seq`` k) holding ``position_m``
    and ``current_a`` (the ``timing`` scenario holds track 0 at 0 A); heartbeats count their
    uptime in ms."""
    c = codec
    cdc = c.ServoCodec()
    return [
        MessageType("PositionSample", c.ID_POSITION_SAMPLE,
                    lambda k: cdc.encode_position_sample(k, position_m, c.PS_REALTIME), True),
        MessageType("CurrentCommand", c.ID_CURRENT_COMMAND,
                    lambda k: cdc.encode_current_command(k, current_a, c.MODE_TRACK_FOLLOW, 0), True),
        MessageType("Heartbeat_plant", c.ID_HEARTBEAT_PLANT,
                    lambda k: cdc.encode_heartbeat(c.NODE_PLANT, c.STATE_RUNNING, 0, 0, 100 * k), False, heartbeat_hz),
        MessageType("Heartbeat_controller", c.ID_HEARTBEAT_CONTROLLER,
                    lambda k: cdc.encode_heartbeat(c.NODE_CONTROLLER, c.STATE_RUNNING, 0, 0, 100 * k), False,
                    heartbeat_hz),
        MessageType("RunControl", c.ID_RUN_CONTROL,
                    lambda k: cdc.encode_run_control(c.RUN_START if k % 2 == 0 else c.RUN_STOP, k), False, 0.0),
    ]


@dataclass
class FrameStats:
    """One message type on a wire over a set of its real frames."""

    name: str
    arbitration_id: int
    length: int                 #: payload bytes the codec produces
    wire_length: int            #: bytes on the wire (CAN FD: padded)
    rate_hz: float
    frames: int
    bits_min: int
    bits_max: int
    bits_mean: float
    stuff_min: int
    stuff_max: int
    unstuffed: int
    fixed_stuff: int
    worst_bits: int
    time_min_s: float
    time_max_s: float
    time_mean_s: float
    worst_time_s: float
    first: FrameBits = field(repr=False)

    def as_dict(self) -> dict:
        us = 1e6
        return {"name": self.name, "id": self.arbitration_id, "bytes": self.length, "wire_bytes": self.wire_length,
                "rate_hz": self.rate_hz, "frames_modelled": self.frames,
                "bits": {"unstuffed": self.unstuffed, "fixed_stuff": self.fixed_stuff,
                         "stuff_min": self.stuff_min, "stuff_max": self.stuff_max,
                         "min": self.bits_min, "max": self.bits_max, "mean": self.bits_mean,
                         "worst": self.worst_bits},
                "time_us": {"min": self.time_min_s * us, "max": self.time_max_s * us,
                            "mean": self.time_mean_s * us, "worst": self.worst_time_s * us},
                "load_pct": {"mean": 100 * self.rate_hz * self.time_mean_s,
                             "max": 100 * self.rate_hz * self.time_max_s,
                             "worst": 100 * self.rate_hz * self.worst_time_s}}


def frame_stats(wire: Wire, name: str, arbitration_id: int, payloads: Iterable[bytes], rate_hz: float,
                *, extended: bool = False) -> FrameStats:
    """Bits and wire time of ``payloads`` sent as ``arbitration_id`` on ``wire``."""
    payloads = [bytes(p) for p in payloads]
    if not payloads:
        raise ValueError(f"{name}: no frames to model")
    lengths = {len(p) for p in payloads}
    if len(lengths) != 1:
        raise ValueError(f"{name}: frames of different lengths {sorted(lengths)}")
    length = lengths.pop()
    frames = [wire.frame(arbitration_id, p, extended=extended) for p in payloads]
    bits = [f.total for f in frames]
    times = [wire.time_s(f) for f in frames]
    first = frames[0]
    return FrameStats(
        name=name, arbitration_id=arbitration_id, length=length, wire_length=len(first.data),
        rate_hz=rate_hz, frames=len(frames), bits_min=min(bits), bits_max=max(bits),
        bits_mean=sum(bits) / len(bits), stuff_min=min(f.stuff_bits for f in frames),
        stuff_max=max(f.stuff_bits for f in frames), unstuffed=first.unstuffed,
        fixed_stuff=first.fixed_stuff_bits, worst_bits=wire.worst_bits(len(first.data), extended=extended),
        time_min_s=min(times), time_max_s=max(times), time_mean_s=sum(times) / len(times),
        worst_time_s=wire.worst_time_s(len(first.data), extended=extended), first=first)


def arbitration_winner(a: FrameBits, b: FrameBits) -> FrameBits:
    """Which of two frames starting together wins arbitration (the first dominant bit
    where their arbitration fields differ: the lower identifier)."""
    fa = arbitration_field(a.arbitration_id, extended=a.extended, remote=a.remote)
    fb = arbitration_field(b.arbitration_id, extended=b.extended, remote=b.remote)
    for x, y in zip(fa, fb):
        if x != y:
            return a if x == "0" else b
    raise ValueError(f"frames {a.arbitration_id:#x} and {b.arbitration_id:#x} have the same arbitration "
                     "field: two nodes may not send them")


def exchange(wire: Wire, rate_hz: float, sample: FrameStats, command: FrameStats,
             others: Sequence[FrameStats] = ()) -> dict:
    """The servo exchange on ``wire`` at ``rate_hz``: bus load, the arbitration wait when
    the two frames contend, the period budget (both frames + that wait) and whether it
    fits the period; each for the modelled frames' longest (``max``) and for the worst
    case any content can give (``worst``)."""
    period = 1.0 / rate_hz
    win = arbitration_winner(sample.first, command.first)
    winner, loser = (sample, command) if win is sample.first else (command, sample)
    out: dict = {"rate_hz": rate_hz, "period_us": period * 1e6,
                 "arbitration": {"winner": winner.name, "winner_id": winner.arbitration_id,
                                 "loser": loser.name, "loser_id": loser.arbitration_id}}
    for key, t in (("max", lambda s: s.time_max_s), ("worst", lambda s: s.worst_time_s)):
        pair = t(sample) + t(command)
        wait = t(winner)
        budget = pair + wait
        servo_load = rate_hz * pair
        total_load = servo_load + sum(o.rate_hz * t(o) for o in others)
        out[key] = {"exchange_us": pair * 1e6, "wait_us": wait * 1e6, "budget_us": budget * 1e6,
                    "servo_load_pct": 100 * servo_load, "load_pct": 100 * total_load,
                    "fits": budget <= period, "fits_without_wait": pair <= period,
                    "budget_periods": budget / period,
                    "max_rate_hz": 1.0 / budget, "max_rate_without_wait_hz": 1.0 / pair}
    mean_pair = sample.time_mean_s + command.time_mean_s
    out["mean"] = {"exchange_us": mean_pair * 1e6, "servo_load_pct": 100 * rate_hz * mean_pair,
                   "load_pct": 100 * (rate_hz * mean_pair + sum(o.rate_hz * o.time_mean_s for o in others))}
    blocking = max((o for o in others), key=lambda o: o.worst_time_s, default=None)
    if blocking is not None:
        out["blocking"] = {"name": blocking.name, "worst_us": blocking.worst_time_s * 1e6}
    return out


def servo_bus_load(wire: Wire, rate_hz: float, *, samples: int | None = None, heartbeat_hz: float = 10.0,
                   messages: Sequence[MessageType] | None = None) -> dict:
    """The servo bus's traffic on ``wire`` at ``rate_hz``: per message type its bits and
    time, and :func:`exchange` for the PositionSample / CurrentCommand pair.  The servo
    frames modelled are ``samples`` consecutive periods (default: one second), as the codec
    encodes them."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise UserError(f"servo rate {rate_hz!r}: expected a positive number of Hz")
    n = samples or max(1, int(round(rate_hz)))
    msgs = list(messages) if messages is not None else servo_messages(heartbeat_hz)
    stats = []
    for m in msgs:
        count = n if m.per_period else max(2, int(math.ceil(m.rate_hz)) if m.rate_hz else 2)
        try:
            stats.append(frame_stats(wire, m.name, m.arbitration_id, (m.encode(k) for k in range(count)),
                                     rate_hz if m.per_period else m.rate_hz))
        except ValueError as exc:
            raise UserError(f"wire {wire.spec}: {m.name}: {exc}") from None
    by = {s.name: s for s in stats}
    sample, command = by["PositionSample"], by["CurrentCommand"]
    others = [s for s in stats if s.name not in ("PositionSample", "CurrentCommand")]
    ex = exchange(wire, rate_hz, sample, command, others)
    return {"wire": {"spec": wire.spec, "kind": wire.kind, "nominal_bitrate": wire.nominal_bitrate,
                     "data_bitrate": wire.data_bitrate, "brs": wire.brs, "bit_timing": wire.timing_dict(),
                     "description": wire.describe()},
            "traffic": {"samples": n, "source": "bridge.codec encoders: PositionSample/CurrentCommand seq 0.."
                        f"{n - 1} holding track 0 at 0 A (the `timing` scenario's frames)"},
            "frames": [s.as_dict() for s in stats], "exchange": ex}
