"""Screenshot of the native Rerun viewer showing a recording (docs/img/rerun_*.png).

Needs an X server and a Vulkan driver; on a headless Debian machine:
``apt-get install xvfb xauth mesa-vulkan-drivers`` (lavapipe: software Vulkan; Mesa's GL
rasteriser lacks the R32Float render target the viewer needs). The recording's own blueprint
is replaced by the same layout with the time cursor at the end of the recording, so the
picture shows the whole flight rather than its first frame.

Usage: python tools/screenshot_viewer.py RECORDING.rrd OUT.png [--size 1600x900]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--size", default="1600x900", help="window size in logical points")
    ap.add_argument("--name", default=None, help="scenario name in the 3D view's title")
    args = ap.parse_args()
    if not args.rrd.is_file():
        raise SystemExit(f"no recording at {args.rrd}")
    if shutil.which("xvfb-run") is None:
        raise SystemExit("xvfb-run not found (apt-get install xvfb xauth mesa-vulkan-drivers)")
    rerun = Path(sys.executable).with_name("rerun")
    with tempfile.TemporaryDirectory() as d:
        rbl = _following_blueprint(args.rrd, Path(d) / "layout.rbl")
        cmd = ["xvfb-run", "-a", "-s", "-screen 0 3840x2160x24", str(rerun), "--renderer",
               "vulkan", str(args.rrd), *([str(rbl)] if rbl else []), "--screenshot-to",
               str(args.out), "--window-size", args.size]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if not args.out.is_file():
        sys.stderr.write(res.stderr[-3000:])
        return 1
    print(args.out)
    return 0


def _following_blueprint(rrd: Path, out: Path) -> Path | None:
    """The recording's layout with the time cursor following the newest data, as an .rbl."""
    from rerun.chunk import RrdReader

    from cosim.sinks.rerun import build_blueprint

    info = _run_info_from(rrd)
    if info is None:
        return None
    app = RrdReader(str(rrd)).recordings()[0].application_id
    build_blueprint(info, follow=True).save(app, str(out))
    return out


def _run_info_from(rrd: Path):
    """Enough of a RunInfo to rebuild the layout: vehicles, spacing, duration, map or not."""
    import math

    from rerun.chunk import RrdReader

    from cosim.sinks import RunInfo

    ids, name, t_end, has_map, path = set(), "run", 0.0, False, None
    for c in RrdReader(str(rrd)).store().stream():
        parts = c.entity_path.strip("/").split("/")
        if parts[:2] == ["world", "uav"] and len(parts) == 3:
            ids.add(int(parts[2]))
        has_map |= parts[0] == "map"
        if not c.is_static and "sim_time" in c.timeline_names:
            d = c.to_record_batch().to_pydict()
            t_end = max([t_end, *[t.total_seconds() for t in d["sim_time"]]])
        if c.entity_path == "/world/mission_path" and c.is_static:
            strip = c.to_record_batch().to_pydict()["LineStrips3D:strips"][0][0]
            path = _Polyline(strip)
        if c.entity_path == "/__properties":
            d = c.to_record_batch().to_pydict()
            name = (d.get("RecordingInfo:name") or [[name]])[0][0] or name
    if not ids:
        return None
    nan = math.nan
    return RunInfo(name=name, out_dir=None, vehicle_ids=tuple(sorted(ids)),
                   origin_lat_deg=0.0 if has_map else nan, origin_lon_deg=0.0 if has_map else nan,
                   origin_alt_m=0.0, path=path, spacing_m=60.0, duration_s=t_end, fdm="?",
                   realtime=False)


class _Polyline:
    """The recorded mission path as p(t): its vertices spread evenly over [0, duration]."""

    def __init__(self, points):
        import numpy as np

        self.xy = np.asarray(points, dtype=float)[:, :2]

    def position(self, t):
        import numpy as np

        t = np.asarray(t, dtype=float)
        span = max(float(np.max(t)), 1e-9)
        i = np.clip(np.round(t / span * (len(self.xy) - 1)).astype(int), 0, len(self.xy) - 1)
        return self.xy[i]

    def velocity(self, t):
        import numpy as np

        return np.zeros((*np.shape(t), 2))


if __name__ == "__main__":
    raise SystemExit(main())
