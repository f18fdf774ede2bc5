#!/usr/bin/env python3
"""OpenCV's solvePnPRansac on a pose-problem set (the format of shared/fixtures/pnp), for
the side-by-side PnP benchmark in the README. Writes {"records": [...]} in the shape
`cfi2p-pnp` (crates/geometry) reads with --baseline.

    pip install opencv-python-headless numpy
    python3 scripts/bench_pnp_opencv.py --problems ../shared/fixtures/pnp --out /tmp/opencv.json
    cargo run --release -p cfi2p-geometry --bin cfi2p-pnp -- --problems ../shared/fixtures/pnp \
        --out /tmp/ours.json --repeat 3 --baseline /tmp/opencv.json

Timing is the minimum of --repeat solves, single-threaded (cv2.setNumThreads(1)), as
cfi2p-pnp does. The call is the reference implementation's (spec §5 step 7).
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np


def load(problems_dir: Path):
    manifest = json.loads((problems_dir / "problems.json").read_text())
    data = (problems_dir / "problems.bin").read_bytes()
    for p in manifest["problems"]:
        n, off = p["n"], p["byte_offset"]
        world = np.frombuffer(data, "<f4", 3 * n, off).reshape(n, 3)
        pixels = np.frombuffer(data, "<f4", 2 * n, off + 12 * n).reshape(n, 2)
        k = np.array(manifest["cameras"][p["camera"]]["K"], dtype=np.float64)
        yield p, world, pixels, k


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    records = []
    for p, world, pixels, k in load(args.problems):
        best = float("inf")
        for _ in range(args.repeat):
            start = time.perf_counter()
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                world, pixels, k, None, iterationsCount=500, reprojectionError=1.0,
                confidence=0.99, flags=cv2.SOLVEPNP_EPNP)
            best = min(best, (time.perf_counter() - start) * 1e3)
        record = {"id": p["id"], "method": "cv_ransac_epnp", "ok": bool(ok), "time_ms": best}
        if ok:
            r, _ = cv2.Rodrigues(rvec)
            r_gt = np.array(p["R_gt"]).reshape(3, 3)
            cos = np.clip((np.trace(r.T @ r_gt) - 1.0) / 2.0, -1.0, 1.0)
            record.update(
                rre_deg=float(np.degrees(np.arccos(cos))),
                rte_m=float(np.linalg.norm(tvec.ravel() - np.array(p["t_gt"]))),
                n_inliers=int(len(inliers)) if inliers is not None else 0)
        records.append(record)
    args.out.write_text(json.dumps({"opencv": cv2.__version__, "records": records}, indent=1))
    print(f"wrote {len(records)} records to {args.out}")


if __name__ == "__main__":
    main()
