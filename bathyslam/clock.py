"""Survey clocks: POSIX (UTC) ping times to GPS time, with the leap seconds of the ping's own
date from ERFA's maintained table (pyerfa, the IAU's SOFA library as astropy ships it).

GPS time ran with UTC at its epoch, 1980-01-06, and has gained every leap second since: 13 s
by 1999, 18 s from 2017. A fixed count puts a 1999 file 5 s off.
"""

from __future__ import annotations

import warnings

import numpy as np

GPS_EPOCH_POSIX_S = 315_964_800.0  # 1980-01-06T00:00:00Z
TAI_MINUS_GPS_S = 19.0
ADJUSTED_OFFSET_S = 1e9  # LAS "adjusted standard GPS time" is GPS seconds less 1e9
POSIX_AFTER_S = 1e8  # ping times past this are POSIX stamps (1973 on), not seconds from start


def is_posix(t_s: np.ndarray) -> bool:
    """Whether ping times are POSIX stamps (a file's clock) rather than seconds from a start."""
    return bool(len(t_s)) and float(np.min(t_s)) > POSIX_AFTER_S


def gps_minus_utc_s(posix_s: np.ndarray) -> np.ndarray:
    """Leap seconds GPS time is ahead of UTC at each POSIX time (s), looked up once per day."""
    import erfa

    posix_s = np.asarray(posix_s, dtype=np.float64)
    days, inverse = np.unique(np.floor(posix_s / 86400.0).astype(np.int64), return_inverse=True)
    dates = (days * 86400).astype("datetime64[s]").astype("datetime64[D]")
    y = dates.astype("datetime64[Y]").astype(np.int64) + 1970
    m = dates.astype("datetime64[M]").astype(np.int64) % 12 + 1
    d = (dates - dates.astype("datetime64[M]")).astype(np.int64) + 1
    with warnings.catch_warnings():  # "dubious year": past the table's last announcement
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        tai_minus_utc = erfa.dat(y.astype(np.int32), m.astype(np.int32), d.astype(np.int32),
                                 np.zeros(len(days)))
    return (np.asarray(tai_minus_utc) - TAI_MINUS_GPS_S)[inverse.reshape(posix_s.shape)]


def adjusted_gps_time(posix_s: np.ndarray) -> np.ndarray:
    """LAS 1.4's adjusted standard GPS time (GPS seconds since its epoch, less 1e9)."""
    posix_s = np.asarray(posix_s, dtype=np.float64)
    return posix_s - GPS_EPOCH_POSIX_S + gps_minus_utc_s(posix_s) - ADJUSTED_OFFSET_S


def iso_times(t_s: np.ndarray) -> list[str]:
    """ISO 8601 UTC (microseconds, 'Z') of POSIX times; seconds as they are otherwise."""
    if is_posix(t_s):
        stamps = (t_s * 1e6).round().astype("int64").astype("datetime64[us]")
        return [f"{s}Z" for s in np.datetime_as_string(stamps, unit="us")]
    return [f"{t:.6f}" for t in t_s]
