"""Build a small tabular survey from scratch and summarise it with `bathyslam info`.

    .venv/bin/python examples/table_survey.py [OUT_DIR]

A boat runs two straight lines over a tilted plane with a bump; each ping's soundings are an
across-track fan in the vehicle frame. The tables follow the columns in the README.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/table_example")
    out.mkdir(parents=True, exist_ok=True)
    # navigation: 2 lines of 100 pings at 1 Hz, 1.5 m/s, heading east then west
    t = np.arange(200, dtype=float)
    x = np.where(t < 100, 1.5 * t, 1.5 * (199 - t))
    y = np.where(t < 100, 0.0, 15.0)
    heading = np.where(t < 100, 0.0, np.pi)
    nav = np.column_stack([t, x, y, np.zeros_like(t), np.zeros_like(t), np.zeros_like(t), heading])
    np.savetxt(out / "navigation.csv", nav, delimiter=",", comments="", fmt="%.6f",
               header="t_s,x_m,y_m,z_m,roll_rad,pitch_rad,heading_rad")
    # soundings: 64 beams over 120 degrees onto z = -8 + 0.02 x + a 1 m bump at (75, 7)
    angles = np.radians(np.linspace(-60, 60, 64))
    rows = []
    for k in range(len(t)):
        c, s = np.cos(heading[k]), np.sin(heading[k])
        for a in angles:
            r = 8.0 / np.cos(a)  # flat-bottom range; refined against the seabed below
            for _ in range(5):
                wx, wy = x[k] - s * r * np.sin(a), y[k] + c * r * np.sin(a)
                depth = 8.0 - 0.02 * wx - np.exp(-((wx - 75) ** 2 + (wy - 7) ** 2) / 50.0)
                r = depth / np.cos(a)
            rows.append((k, 0.0, r * np.sin(a), -r * np.cos(a)))
    np.savetxt(out / "soundings.csv", np.array(rows), delimiter=",", comments="",
               fmt=["%d", "%.4f", "%.4f", "%.4f"], header="ping,x_m,y_m,z_m")
    print(f"wrote {out}/navigation.csv and {out}/soundings.csv")
    subprocess.run([sys.executable, "-m", "bathyslam", "info", str(out)], check=True)


if __name__ == "__main__":
    main()
