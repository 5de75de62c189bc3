"""Oscilloscope records written byte by byte to each format's documented
layout (test data; independent of magfilter's and RigolWFM's readers).

- LeCroy: the LECROY_2_3 WAVEDESC template (346 bytes) from the
  instruments' remote-control manual, then the 16- or 8-bit WAVE_ARRAY_1.
- Tektronix ISF: ``:WFMPRE:`` header of ``KEY VALUE;`` pairs, then
  ``:CURVE #<n><count>`` and the binary curve (programmer manual, WFMOutpre).
- Keysight/Agilent ``.bin``: the ``AG10`` file header, a 140-byte waveform
  header and a 12-byte data header per waveform, float32 volts (the
  InfiniiVision/Infiniium user's guide, "binary data file format").
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np


def write_trc(path: Path, adc: np.ndarray, gain: float, offset: float, dt: float, t0: float,
              source: int = 0, vert_unit: str = "V", little: bool = True, word: bool = True) -> None:
    """LECROY_2_3 record: ``V = gain * adc - offset``, ``t = t0 + k dt``."""
    e = "<" if little else ">"
    adc = np.asarray(adc)
    data = adc.astype(e + ("i2" if word else "i1")).tobytes()
    d = bytearray(346)

    def put(off: int, fmt: str, *vals) -> None:
        struct.pack_into(e + fmt, d, off, *vals)

    d[0:8] = b"WAVEDESC"
    d[16:26] = b"LECROY_2_3"
    put(32, "H", 1 if word else 0)           # COMM_TYPE: 0 byte, 1 word
    put(34, "H", 1 if little else 0)         # COMM_ORDER: 0 HIFIRST, 1 LOFIRST
    put(36, "i", 346)                        # WAVE_DESCRIPTOR
    put(40, "i", 0)                          # USER_TEXT
    put(48, "i", 0)                          # TRIGTIME_ARRAY
    put(52, "i", 0)                          # RIS_TIME_ARRAY
    put(60, "i", len(data))                  # WAVE_ARRAY_1
    d[76:83] = b"WAVEPRO"                    # INSTRUMENT_NAME
    put(116, "i", adc.size)                  # WAVE_ARRAY_COUNT
    put(124, "i", 0)                         # FIRST_VALID_PNT
    put(128, "i", adc.size - 1)              # LAST_VALID_PNT
    put(148, "i", 1)                         # SWEEPS_PER_ACQ
    put(156, "f", gain)                      # VERTICAL_GAIN
    put(160, "f", offset)                    # VERTICAL_OFFSET
    put(164, "f", 32512.0 if word else 127.0)   # MAX_VALUE
    put(168, "f", -32768.0 if word else -128.0)  # MIN_VALUE
    put(172, "h", 16 if word else 8)         # NOMINAL_BITS
    put(174, "h", 1)                         # NOM_SUBARRAY_COUNT
    put(176, "f", dt)                        # HORIZ_INTERVAL
    put(180, "d", t0)                        # HORIZ_OFFSET
    u = vert_unit.encode()
    d[196:196 + len(u)] = u                  # VERTUNIT
    d[244:245] = b"S"                        # HORUNIT
    put(328, "f", 1.0)                       # PROBE_ATT
    put(344, "H", source)                    # WAVE_SOURCE: 0 = C1 ... 3 = C4
    Path(path).write_bytes(bytes(d) + data)


def write_isf(path: Path, adc: np.ndarray, ymult: float, yoff: float, yzero: float, xincr: float,
              xzero: float, pt_off: int = 0, channel: str = "Ch1", yunit: str = "V", msb: bool = True) -> None:
    """Tektronix ISF: ``V = yzero + ymult (adc - yoff)``, ``t = xzero + (k - pt_off) xincr``."""
    adc = np.asarray(adc)
    data = adc.astype((">" if msb else "<") + "i2").tobytes()
    head = (f':WFMPRE:BYT_NR 2;BIT_NR 16;ENCDG BIN;BN_FMT RI;BYT_OR {"MSB" if msb else "LSB"};'
            f'WFID "{channel}, DC coupling, 2.0E-3 V/div, 1.0E-4 s/div, {adc.size} points, Sample mode";'
            f'NR_PT {adc.size};PT_FMT Y;XUNIT "s";XINCR {xincr!r};XZERO {xzero!r};PT_OFF {pt_off};'
            f'YUNIT "{yunit}";YMULT {ymult!r};YOFF {yoff!r};YZERO {yzero!r};VSCALE 2.0E-3;:CURVE ')
    count = str(len(data))
    Path(path).write_bytes(head.encode() + f"#{len(count)}{count}".encode() + data + b"\n")


def write_keysight_bin(path: Path, waves: list[tuple[np.ndarray, float, float, str]]) -> None:
    """Agilent/Keysight ``AG10`` file; each wave ``(volts, x_increment, x_origin, label)``."""
    body = b""
    for volts, dx, x0, label in waves:
        v = np.asarray(volts, "<f4")
        wh = struct.pack("<iiiiifdddii16s16s24s16sdI", 140, 1, 1, v.size, 1, float(dx * v.size), float(x0),
                         float(dx), float(x0), 2, 1, b"15 DEC 2026", b"19:00:00", b"DSOX3034T:MY123",
                         label.encode(), 0.0, 0)
        assert len(wh) == 140
        dh = struct.pack("<ihhi", 12, 1, 4, v.nbytes)
        body += wh + dh + v.tobytes()
    head = struct.pack("<2s2sii", b"AG", b"10", 12 + len(body), len(waves))
    Path(path).write_bytes(head + body)
