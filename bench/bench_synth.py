"""Benchmark of the synthetic world generator (`data.synth.generate`).

    python bench/bench_synth.py [--scenes 6] [--image-size 400x225] [--trainval] [--out DIR]

Prints a table: median seconds per scene without images, with images, and with images and the
ray-cast LIDAR_TOP point clouds (same scenes, same seed, one run), their ratios, and with --trainval the no-images generation of a trainval-sized dataset
(850 scenes, ~34k keyframes) in a child process: wall time, CPU time and peak RSS.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def per_scene(scenes: int, images: bool, size: tuple, out: Path, lidar: bool = False) -> dict:
    from data.synth import generate

    generate(out / "warm", scenes=1, images=False, progress=False)  # maps built and cached once
    d = out / ("noimg" if not images else "img+lidar" if lidar else "img")
    t, c = time.perf_counter(), time.process_time()
    s = generate(d, scenes=scenes, images=images, image_size=size, progress=False, lidar=lidar)
    s["wall"] = time.perf_counter() - t
    s["cpu_per_scene"] = (time.process_time() - c) / scenes
    lid = d / "samples" / "LIDAR_TOP"
    s["lidar_kb_per_keyframe"] = (sum(f.stat().st_size for f in lid.iterdir()) / 1e3 / s["samples"]
                                  if lid.is_dir() else 0.0)
    return s


def trainval(out: Path, scenes: int) -> dict:
    code = ("import json,sys,time; sys.path.insert(0, %r); from data.synth import generate; t=time.perf_counter(); "
            "s=generate(%r, scenes=%d, images=False, progress=True); s['wall']=time.perf_counter()-t; "
            "print(json.dumps(s))" % (str(ROOT), str(out), scenes))
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if p.returncode:
        sys.stderr.write(p.stderr)
        raise SystemExit(p.returncode)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    s = json.loads(p.stdout.strip().splitlines()[-1])
    s["cpu"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    s["peak_rss_gib"] = r1.ru_maxrss / 2**20  # kilobytes on Linux
    s["bytes"] = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=6, help="scenes per timing (default 6)")
    ap.add_argument("--image-size", default="400x225")
    ap.add_argument("--trainval", action="store_true", help="also generate 850 scenes without images")
    ap.add_argument("--trainval-scenes", type=int, default=850)
    ap.add_argument("--out", default=None, help="where to write (default: a temp dir, removed after)")
    a = ap.parse_args()
    size = tuple(int(v) for v in a.image_size.split("x"))
    tmp = tempfile.TemporaryDirectory(prefix="bench_synth_") if a.out is None else None
    out = Path(a.out or tmp.name)
    print(f"machine: {os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}; scenes per timing: {a.scenes}")
    no = per_scene(a.scenes, False, size, out)
    im = per_scene(a.scenes, True, size, out)
    li = per_scene(a.scenes, True, size, out, lidar=True)
    print()
    print(f"{'':28}{'no images':>12}{'images ' + a.image_size:>18}{'+ lidar':>10}{'img/no':>8}{'lidar/img':>10}")

    def row(name, key, fmt):
        x, y, z = (key(r) for r in (no, im, li))
        ratios = f"{y / x:>8.1f}{z / y:>10.2f}" if x and y else ""
        print(f"{name:28}{x:>12{fmt}}{y:>18{fmt}}{z:>10{fmt}}{ratios}")

    row("median s / scene", lambda r: r["seconds_per_scene_median"], ".3f")
    row("cpu s / scene (mean)", lambda r: r["cpu_per_scene"], ".3f")
    row("wall s (all scenes + setup)", lambda r: r["wall"], ".2f")
    print(f"{'  of which render s':28}{no['seconds']['render']:>12.2f}{im['seconds']['render']:>18.2f}"
          f"{li['seconds']['render']:>10.2f}")
    print(f"{'  of which lidar s':28}{no['seconds']['lidar']:>12.2f}{im['seconds']['lidar']:>18.2f}"
          f"{li['seconds']['lidar']:>10.2f}")
    print(f"{'lidar kB / keyframe':28}{0:>12.0f}{0:>18.0f}{li['lidar_kb_per_keyframe']:>10.0f}")
    print(f"{'annotations / keyframe':28}{no['annotations_per_sample']:>12.1f}{im['annotations_per_sample']:>18.1f}"
          f"{li['annotations_per_sample']:>10.1f}")
    if a.trainval:
        s = trainval(out / "trainval", a.trainval_scenes)
        print()
        print(f"trainval-sized, no images ({a.trainval_scenes} scenes)")
        print(f"{'scenes':>8}{'keyframes':>11}{'annotations':>13}{'wall s':>9}{'cpu s':>8}{'s/scene':>9}"
              f"{'peak RSS GiB':>14}{'GB on disk':>12}")
        print(f"{s['scenes']:>8}{s['samples']:>11}{s['annotations']:>13}{s['wall']:>9.1f}{s['cpu']:>8.1f}"
              f"{s['wall'] / s['scenes']:>9.3f}{s['peak_rss_gib']:>14.2f}{s['bytes'] / 1e9:>12.2f}")
        print("command shares:", json.dumps(s["command_shares"]))
        print("class shares:", json.dumps(s["class_shares"]))
        print("long-tail share:", s["long_tail_share"])
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
