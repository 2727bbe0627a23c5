"""Open a run's recording.rrd in the rerun viewer and save a PNG of its default blueprint.

    .venv/bin/python scripts/screenshot_recording.py RUN_DIR [-o PNG] [--tab "SLAM replay"] [--at
    1200]

The viewer runs headless (rerun's own offscreen mode, no display or Xvfb needed) on software
Vulkan: on Debian/Ubuntu `apt-get install -y mesa-vulkan-drivers` provides it. The script
waits until the recording is loaded, puts the time cursor at the end (the default, final
state) or at `--at` seconds of `ping_time`, shows the tab `--tab` (default: the one the
recording opens on), then asks the viewer for the screenshot. Default output:
RUN_DIR/recording.png.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import sys
import time
import warnings
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _show_tab(viewer, name: str) -> None:
    """Make the tab called `name` the active one in the viewer's blueprint."""
    bp = viewer.get_blueprint().blueprint
    tabs = [k for k, v in bp.items() if "active_tab" in v.get("ContainerBlueprint", {})]
    wanted = [k for k, v in bp.items()
              if v.get("ContainerBlueprint", {}).get("display_name") == name]
    if not tabs or not wanted:
        raise SystemExit(f"no tab {name!r} in the recording's blueprint")
    bp[tabs[0]]["ContainerBlueprint"]["active_tab"] = wanted[0].lstrip("/")
    viewer.set_blueprint(bp, of="recording")


def screenshot(rrd: Path, png: Path, *, tab: str | None = None, at_s: float | None = None,
               settle_s: float = 8.0) -> Path:
    """Open `rrd` in a headless viewer (it renders at 1920 x 1080), wait for it to load and
    settle, save `png`."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from rerun.experimental import ViewerClient

    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    viewer = ViewerClient.spawn(headless=True, port=_free_port(), executable_path=exe,
                                hide_welcome_screen=True)
    try:
        viewer.open(str(rrd.resolve()))
        deadline = time.monotonic() + 300
        while viewer.get_state().loading or not viewer.get_state().recordings:
            if time.monotonic() > deadline:
                raise SystemExit(f"{rrd}: the viewer did not finish loading it in 300 s")
            time.sleep(0.5)
        if tab:
            _show_tab(viewer, tab)
        if at_s is None:
            viewer.set_time("ping_time", play_state="following")  # the last state
        else:
            viewer.set_time("ping_time", duration=at_s, play_state="paused")
        time.sleep(settle_s)  # let the software renderer draw every view
        png.parent.mkdir(parents=True, exist_ok=True)
        for attempt in range(30):  # a software-rendered frame of millions of points is slow
            try:
                viewer.save_screenshot(str(png.resolve()))
                break
            except TimeoutError:
                if attempt == 29:
                    raise SystemExit(f"{rrd}: the viewer did not render a frame in time")
                time.sleep(5)
    finally:
        viewer.quit()
    return png


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path,
                        help="a run folder with recording.rrd, e.g. runs/demo")
    parser.add_argument("-o", "--output", type=Path,
                        help="PNG to write (default RUN_DIR/recording.png)")
    parser.add_argument("--tab", help='the tab to show, e.g. "SLAM replay" or "loops"')
    parser.add_argument("--at", type=float, help="ping_time in seconds (default: the end)")
    args = parser.parse_args()
    rrd = args.run_dir / "recording.rrd"
    if not rrd.is_file():
        raise SystemExit(f"{rrd}: missing (run without --no-viz)")
    out = screenshot(rrd, args.output or args.run_dir / "recording.png", tab=args.tab, at_s=args.at)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
