"""Oscilloscope records written byte by byte to each format's documented
layout (test data; independent of magfilter's and RigolWFM's readers).

- LeCroy: the LECROY_2_3 WAVEDESC template (346 bytes) from the
  instruments' remote-control manual, then the 16- or 8-bit WAVE_ARRAY_1.
- Tektronix ISF: ``:WFMPRE:`` header of ``KEY VALUE;`` pairs, then
  ``:CURVE #<n><count>`` and the binary curve (programmer manual, WFMOutpre).
- Keysight/Agilent ``.bin``: the ``AG10`` file header, a 140-byte waveform
  header and a 12-byte data header per waveform, float32 volts (the
  InfiniiVision/Infiniium user's guide, "binary data file format").
- Rigol DS1000E/D ``.wfm``: the 276-byte little-endian header of Rigol's
  "DS1000E/D WFM structure instruction" (as RigolWFM's ``rigol_1000e_wfm``
  Kaitai description lays it out: magic ``a5 a5 00 00``, the channel-1
  depth at byte 28, two 24-byte channel headers from byte 34, the time
  header at byte 84, trigger headers, the channel-2 depth at byte 232),
  then one unsigned byte per sample and channel.  Volts are
  ``scale (125 - raw) - shift scale`` with ``scale = 1e-6 scale_measured
  probe / 25`` (a division is 25 counts); times are ``offset - depth dt / 2
  + k dt`` with ``dt = 1 / sample_rate`` and the offset in picoseconds.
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


def write_rigol_1000e_wfm(path: Path, raw: list[np.ndarray | None], scale_uv: list[int], shift: list[int],
                          probe: list[float], sample_rate: float, offset_ps: int, scale_ps: int = 10 ** 9) -> None:
    """Rigol DS1000E ``.wfm`` of two channels (``raw[i]`` uint8 samples, or
    None for a channel that is off): ``scale_uv`` the measured vertical
    scale, microvolts per division, ``shift`` the measured offset in counts,
    ``probe`` the probe ratio; ``sample_rate`` Hz (stored as float32),
    ``offset_ps`` the trigger offset, ``scale_ps`` the time per division."""
    on = [r is not None for r in raw]
    depth = next(len(r) for r in raw if r is not None)
    h = bytearray(276)
    struct.pack_into("<4s", h, 0, b"\xa5\xa5\x00\x00")
    struct.pack_into("<I", h, 28, depth)                 # channel 1 memory depth (no roll-stop padding)
    struct.pack_into("<B", h, 32, 0)                     # active channel
    for i in range(2):
        # unknown u2, scale_display s4, shift_display s2, u1, u1, probe f4, invert_disp u1, enabled u1,
        # inverted u1, unknown u1, scale_measured s4, shift_measured s2
        struct.pack_into("<HihBBfBBBBih", h, 34 + 24 * i, 0, scale_uv[i], shift[i], 0, 0, probe[i], 0,
                         1 if on[i] else 0, 0, 0, scale_uv[i], shift[i])
    time = struct.pack("<qqfqq", scale_ps, offset_ps, sample_rate, scale_ps, offset_ps)
    h[84:84 + 36] = time                                 # time header (after time_offset u1 and a pad byte)
    h[142] = 0                                           # trigger mode: edge (channel 2 shares channel 1's time)
    struct.pack_into("<I", h, 232, depth if on[1] else 0)  # channel 2 memory depth
    h[236:236 + 36] = time
    struct.pack_into("<f", h, 272, 0.0)                  # logic analyser sample rate
    body = b"".join(np.asarray(r, np.uint8).tobytes() for r in raw if r is not None)
    Path(path).write_bytes(bytes(h) + body)
