"""Read speed of the vendor-format readers: soundings per second per format, beside the chosen
library's own plain read loop on the same file (what the library costs before bathyslam
turns its records into a georeferenced Survey).

    .venv/bin/python benchmarks/bench_formats.py [--repeat 5]

Reads the real cut-outs in ../shared/data/real and a larger GSF written by `simulate --format
gsf` (the demo survey, ~1.2 M soundings in two line files). Each timing is the median of
`--repeat` reads in this process after one warm-up read (imports excluded). Writes
benchmarks/results/formats.md.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

from results_table import median_time, save_table

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


def plain_gsf(path: Path) -> int:
    from GSFU.gsfu import gsf

    return sum(len(r["Beams"]["Depth_m"]) for _, _, r in gsf(str(path)).iter_records(
        "SWATH_BATHYMETRY_PING"))


def plain_kmall(path: Path) -> int:
    from KMALL.kmall import kmall

    k = kmall(str(path))
    k.index_file()
    k.OpenFiletoRead()
    n = 0
    for offset in k.Index[k.Index["MessageType"] == "b'#MRZ'"]["ByteOffset"]:
        k.FID.seek(int(offset))
        n += len(k.read_EMdgmMRZ()["sounding"]["z_reRefPoint_m"])
    k.closeFile()
    return n


def plain_xtf(path: Path) -> int:
    import pyxtf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, packets = pyxtf.xtf_read(str(path))
    return sum(len(p.data) for p in packets.get(pyxtf.XTFHeaderType.qinsy_r2sonic_bathy, []))


PLAIN = {"gsf": ("gsfu iter_records", plain_gsf), "kmall": ("pykmall index + MRZ", plain_kmall),
         "xtf": ("pyxtf xtf_read (packets only)", plain_xtf),
         "kongsberg_all": ("(bathyslam's own parser)", None)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    from bathyslam.io import detect_format, open_path

    with tempfile.TemporaryDirectory() as tmp:
        sim = Path(tmp) / "demo_gsf"
        subprocess.run([sys.executable, "-m", "bathyslam", "simulate",
                        str(ROOT / "configs/synthetic.yaml"),
                        "-o", str(sim), "--format", "gsf"], check=True, cwd=ROOT,
                       capture_output=True)
        files = sorted(REAL.glob("*")) if REAL.is_dir() else []
        files = [f for f in files if f.suffix.lower() in (".gsf", ".all", ".mb56", ".kmall",
                                                          ".xtf")]
        files.append(sorted(sim.glob("*.gsf"))[0])
        rows = ["| file | format | pings | soundings | bathyslam read (s) | soundings / s | "
                "library's plain loop | plain loop (s) |",
                "| --- | --- | ---: | ---: | ---: | ---: | --- | ---: |"]
        for f in files:
            fmt = detect_format(f)
            s = open_path(f)
            t = median_time(lambda: open_path(f), args.repeat)  # open_path above warmed it up
            label, plain = PLAIN[fmt]
            if plain:
                plain(f)
            tp = f"{median_time(lambda: plain(f), args.repeat):.3f}" if plain else "-"
            name = f.name if f.parent == REAL else f"{f.name} (simulated demo, one line)"
            rows.append(f"| {name} | {fmt} | {s.n_pings:,} | {s.n_soundings:,} | {t:.3f} | "
                        f"{s.n_soundings / t:,.0f} | {label} | {tp} |")
    save_table("formats", "Vendor-format read speed", rows)


if __name__ == "__main__":
    main()
