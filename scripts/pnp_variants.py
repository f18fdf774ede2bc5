#!/usr/bin/env python3
"""PnP variants on the correspondences of an evaluation, to see whether the solver or the
matches limit the pose.

    cargo run --release --bin cfi2p-eval -- --config C --checkpoint CKPT --out EVAL --write-matches
    pip install opencv-python-headless numpy
    python3 scripts/pnp_variants.py EVAL

Reads EVAL/matches/*.json and prints, per variant, RR (5 m / 10°) and the median RTE and
geodesic RRE over all pairs, plus how coherent the match errors are (per candidate and per
pair). RTE is |t_est - t_gt| of the perturbed -> camera pose, as in cfi2p-eval.
"""
import glob
import json
import sys
from collections import defaultdict

import cv2
import numpy as np

FAIL = (np.inf, np.inf)


def errors(P, G):
    if P is None:
        return FAIL
    R = P[:3, :3] @ G[:3, :3].T
    rre = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    return np.linalg.norm(P[:3, 3] - G[:3, 3]), rre


def pose(rvec, tvec):
    P = np.eye(4)
    P[:3, :3] = cv2.Rodrigues(rvec)[0]
    P[:3, 3] = tvec.ravel()
    return P


def refine(P, X, x, K):
    rvec, tvec = cv2.solvePnPRefineLM(X, x, K, None, cv2.Rodrigues(P[:3, :3])[0], P[:3, 3].reshape(3, 1).copy())
    return pose(rvec, tvec)


def ransac(X, x, K, thr):
    """OpenCV's EPnP RANSAC (the reference's call), then LM on its inliers."""
    if len(X) < 6:
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X, x, K, None, iterationsCount=500, reprojectionError=thr, confidence=0.99,
        flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 4:
        return None
    return refine(pose(rvec, tvec), X[inl.ravel()], x[inl.ravel()], K)


def residuals(P, X, x, K):
    c = X @ P[:3, :3].T + P[:3, 3]
    uv = np.stack([K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2], K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]], 1)
    return np.linalg.norm(uv - x, axis=1)


def candidate_filter(P, X, x, K, cand):
    """Keep only candidates whose median residual is under 2 px, refit, three times."""
    for _ in range(3):
        r = residuals(P, X, x, K)
        keep = np.zeros(len(X), bool)
        for c in np.unique(cand):
            i = cand == c
            if np.median(r[i]) < 2.0:
                keep |= i & (r < 3.0)
        if keep.sum() < 6:
            break
        P = refine(P, X[keep], x[keep], K)
    return P


def main(folder):
    files = sorted(glob.glob(f"{folder}/matches/*.json"))
    if not files:
        sys.exit(f"no {folder}/matches/*.json (run cfi2p-eval with --write-matches)")
    rows = defaultdict(list)
    cand_offset, cand_spread, pair_offset = [], [], []
    for f in files:
        m = json.load(open(f))
        fx, fy, cx, cy = m["intrinsics"]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        G = np.array(m["gt_pose"])
        X = np.array(m["pts3d"], np.float64)
        x = np.array(m["pts2d"], np.float64)
        d = x - np.array(m["gt_pts2d"])
        e = np.linalg.norm(d, axis=1)
        scores = np.array(m["scores"])
        cand = np.array(m["candidates"])
        ours = None if m["pose"] is None else np.array(m["pose"])
        rows["cfi2p-eval (LO-RANSAC)"].append(errors(ours, G))
        good = e < 2
        rows["correct matches only (< 2 px)"].append(errors(ransac(X[good], x[good], K, 3.0), G))
        for thr in (2.0, 3.0):
            rows[f"OpenCV EPnP RANSAC {thr:g} px + LM"].append(errors(ransac(X, x, K, thr), G))
        rows["candidate filter on ours"].append(
            errors(None if ours is None else candidate_filter(ours, X, x, K, cand), G))
        top = scores >= np.median(scores)
        rows["top half by confidence"].append(errors(ransac(X[top], x[top], K, 3.0), G))
        for c in np.unique(cand):
            i = cand == c
            if i.sum() >= 3:
                mu = d[i].mean(0)
                cand_offset.append(np.linalg.norm(mu))
                cand_spread.append(np.sqrt(((d[i] - mu) ** 2).sum(1).mean()))
        pair_offset.append(np.median(d, 0))
    print(f"{len(files)} pairs")
    print("| variant | RR (%) | median RTE (m) | median RRE, geodesic (°) |\n|---|---|---|---|")
    for name, v in rows.items():
        v = np.array(v)
        rr = np.mean((v[:, 0] < 5) & (v[:, 1] < 10))
        print(f"| {name} | {100 * rr:.1f} | {np.median(v[:, 0]):.2f} | {np.median(v[:, 1]):.2f} |")
    po = np.abs(np.array(pair_offset))
    print(f"match error, median over candidates: |mean offset| {np.median(cand_offset):.2f} px, "
          f"rms about it {np.median(cand_spread):.2f} px; per pair |median offset| "
          f"x {np.median(po[:, 0]):.2f} px, y {np.median(po[:, 1]):.2f} px")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else ".")
