#!/usr/bin/env python3
"""onnxruntime's time for a full policy query on a dexflow model directory (the baseline of
`dexflow bench policy`): the encoder once and the noise net 10 times, single-threaded, on the same
ONNX files tract runs. Prints one JSON object: {"query_ms_median": ..., "runs": N, "onnxruntime": version}.
Usage: python3 tools/python/bench_onnxruntime_policy.py MODEL_DIR [--runs N]"""
import argparse
import json
import os
import sys
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model_dir")
    ap.add_argument("--runs", type=int, default=10)
    a = ap.parse_args()
    try:
        import onnxruntime as ort
    except ImportError:
        sys.exit("onnxruntime is not installed (bash tools/setup.sh --export)")
    meta = json.load(open(os.path.join(a.model_dir, "policy.json")))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = lambda f: ort.InferenceSession(
        os.path.join(a.model_dir, meta["files"][f]["path"]), opts, providers=["CPUExecutionProvider"]
    )
    enc, net = sess("encoder"), sess("noise_net")
    rng = np.random.default_rng(0)
    to, k, pd, ld = meta["obs_horizon"], meta["num_points"], meta["point_dim"], meta["low_dim"]
    points = rng.uniform(-0.5, 0.5, (to, k, pd)).astype(np.float32)
    low = np.zeros((to, ld), np.float32)
    x = rng.standard_normal((1, meta["pred_horizon"], meta["action_dim"])).astype(np.float32)
    steps = meta.get("scheduler", {}).get("num_inference_steps", 10)
    train = meta.get("scheduler", {}).get("num_train_timesteps", 100)
    timesteps = [t * (train // steps) for t in reversed(range(steps))]

    def query():
        cond = enc.run(None, {"points": points, "low_dim": low})[0]
        for t in timesteps:
            net.run(None, {"sample": x, "timestep": np.array([t], np.int64), "global_cond": cond})

    query()
    times = []
    for _ in range(a.runs):
        t0 = time.perf_counter()
        query()
        times.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({"query_ms_median": float(np.median(times)), "runs": a.runs, "onnxruntime": ort.__version__}))


if __name__ == "__main__":
    main()
