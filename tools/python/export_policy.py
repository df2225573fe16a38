#!/usr/bin/env python3
"""Writes a dexflow policy model directory (operators/policy/MODEL_FORMAT.md, format 1).

usage: export_policy.py [--size small|paper] [--down-dims A,B,C] [--step-embed-dim N] [--out DIR]
                        [--seed N] [--stats FILE] [--name NAME] [--no-golden] [--timing-runs N]

What it writes (into --out)
  encoder.onnx    DexCap's point-cloud observation encoder: a shared per-point MLP 6 -> 32 -> 64 ->
                  128 -> 256 (ReLU), a max-pool over the points, a linear layer to 64 features; per
                  observation step [features (64), low_dim (46)], the 3 steps concatenated oldest
                  first into global_cond [1, 330].
  noise_net.onnx  diffusion_policy's ConditionalUnet1D (kernel 5, GroupNorm(8), Mish, FiLM with
                  predicted scale and bias), fed [1, 20, 46] actions, an int64 timestep [1] and
                  global_cond [1, 330]; down dims 256/512/1024 and a 256-wide step embedding for
                  --size paper (DexCap's, 70 M parameters), 16/32/64 and 32 for --size small
                  (0.58 M parameters, 2.4 MB: small enough to ship in the repository).
  policy.json     the metadata: horizons, shapes, the network description, DexCap's DDIM settings,
                  the normalisation ranges of --stats, the SHA-256 of both ONNX files.
  golden.json     test vectors (unless --no-golden, which deletes stale ones): a seeded point cloud
  golden.bin      and low-dim observation, the encoder's output, the initial noise, the first
                  noise prediction and the 10 DDIM samples, run by onnxruntime (CPU) with a float32
                  numpy DDIM, and the unnormalised action chunk.

The weights are random (torch.manual_seed(--seed), PyTorch's default initialisation): the model is
marked "trained": false and serves numerics tests and latency measurements. The same seed and
stats give byte-identical ONNX files with the same torch and onnx versions.

Checks (any failure exits non-zero)
  - GroupNorm's group count divides every channel count; the horizon halves cleanly at every level;
  - onnx.checker accepts both files; their input/output names, element types and static shapes
    are exactly those of MODEL_FORMAT.md;
  - onnxruntime agrees with PyTorch: the encoder on the golden observation, the noise net at every
    one of the 10 timesteps of the golden DDIM trajectory (max |difference| must stay under
    --tolerance, default 1e-5 absolute plus 1e-5 relative to the output's magnitude).

It prints the parameter counts, the file sizes and the single-thread onnxruntime latency
(intra_op_num_threads=1, median of --timing-runs): one encoder call, one noise-net call, and the
full 10-step query (encoder once + 10 noise-net calls; the numpy DDIM steps included).

Dependencies: torch, onnx, onnxruntime, numpy (`bash tools/setup.sh --export` installs them).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]

# The fixed shapes of the format (MODEL_FORMAT.md, DOMAIN.md "Policy (DexIL ...)").
OBS_HORIZON = 3
PRED_HORIZON = 20
ACTION_HORIZON = 10
ACTION_DIM = 46
LOW_DIM = 46
NUM_POINTS = 1000
POINT_DIM = 6
OBS_FEATURE_DIM = 64
POINTNET_DIMS = [POINT_DIM, 32, 64, 128, 256]
COND_DIM = OBS_HORIZON * (OBS_FEATURE_DIM + LOW_DIM)
KERNEL_SIZE = 5
N_GROUPS = 8
OPSET = 17

# diffusers' DDIMScheduler as DexCap configures it.
SCHEDULER = {
    "num_train_timesteps": 100,
    "num_inference_steps": 10,
    "beta_schedule": "squaredcos_cap_v2",
    "clip_sample": True,
    "set_alpha_to_one": True,
    "steps_offset": 0,
    "prediction_type": "epsilon",
}

# diffusion_policy's LinearNormalizer, `limits` mode, as DexCap uses it.
OUT_MIN = np.float32(-0.999999)
OUT_MAX = np.float32(0.999999)
RANGE_EPS = np.float32(1e-4)

SIZES = {
    "small": {"down_dims": [16, 32, 64], "diffusion_step_embed_dim": 32},
    "paper": {"down_dims": [256, 512, 1024], "diffusion_step_embed_dim": 256},
}
DEFAULT_OUT = {
    "small": REPO / "operators" / "policy" / "models" / "small",
    "paper": REPO / "target" / "models" / "paper",
}
DEFAULT_STATS = REPO / "operators" / "policy" / "models" / "stats_sim.json"

# Index ranges of the low-dim observation (MODEL_FORMAT.md "Layouts").
LOW_DIM_QUATS = [range(38, 42), range(42, 46)]
LOW_DIM_POS = [range(32, 35), range(35, 38)]


def fail(message: str) -> None:
    print(f"export_policy.py: error: {message}", file=sys.stderr)
    sys.exit(1)


def say(message: str) -> None:
    print(f"export_policy.py: {message}", flush=True)


# ----------------------------------------------------------------------------------------------
# The networks (PyTorch). Written for export: every shape is a Python constant, so the ONNX graphs
# carry no shape arithmetic of their own beyond what torch's GroupNorm export emits.
# ----------------------------------------------------------------------------------------------


def build_networks(torch, down_dims: list[int], step_embed_dim: int):
    nn = torch.nn

    class PointNetEncoder(nn.Module):
        """Per observation step: a shared per-point MLP, max over the points, a linear layer to
        the feature size; then [feature, low_dim] per step, steps concatenated oldest first."""

        def __init__(self):
            super().__init__()
            self.mlp = nn.ModuleList(
                nn.Linear(a, b) for a, b in zip(POINTNET_DIMS[:-1], POINTNET_DIMS[1:])
            )
            self.proj = nn.Linear(POINTNET_DIMS[-1], OBS_FEATURE_DIM)

        def forward(self, points, low_dim):
            h = points  # [obs_horizon, num_points, point_dim]
            for layer in self.mlp:
                h = torch.relu(layer(h))
            h = torch.amax(h, dim=1)  # [obs_horizon, 256]
            feature = self.proj(h)  # [obs_horizon, obs_feature_dim]
            per_step = torch.cat([feature, low_dim], dim=-1)
            return per_step.reshape(1, COND_DIM)

    class StepEmbedding(nn.Module):
        """Transformer-style sinusoidal embedding of the timestep: [sin(t f_k), cos(t f_k)] with
        f_k = exp(-k ln(10000) / (half - 1)), k = 0 .. half - 1."""

        def __init__(self, dim: int):
            super().__init__()
            half = dim // 2
            k = torch.arange(half, dtype=torch.float32)
            self.register_buffer("freqs", torch.exp(k * -(math.log(10000.0) / (half - 1))))

        def forward(self, timestep):
            arg = timestep.to(torch.float32)[:, None] * self.freqs[None, :]
            return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)

    class Conv1dBlock(nn.Module):
        """Conv1d ('same' padding) -> GroupNorm -> Mish."""

        def __init__(self, c_in: int, c_out: int):
            super().__init__()
            self.conv = nn.Conv1d(c_in, c_out, KERNEL_SIZE, padding=KERNEL_SIZE // 2)
            self.norm = nn.GroupNorm(N_GROUPS, c_out)
            self.act = nn.Mish()

        def forward(self, x):
            return self.act(self.norm(self.conv(x)))

    class FiLMResBlock(nn.Module):
        """diffusion_policy's ConditionalResidualBlock1D with cond_predict_scale: two conv blocks,
        the first one's output modulated per channel by scale and bias predicted from the
        conditioning (Mish -> Linear), plus a residual (1x1 conv where the channel count changes)."""

        def __init__(self, c_in: int, c_out: int, cond_dim: int):
            super().__init__()
            self.c_out = c_out
            self.block1 = Conv1dBlock(c_in, c_out)
            self.block2 = Conv1dBlock(c_out, c_out)
            self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
            self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

        def forward(self, x, cond):
            h = self.block1(x)
            film = self.film(cond).reshape(1, 2, self.c_out, 1)
            h = film[:, 0] * h + film[:, 1]
            h = self.block2(h)
            return h + self.residual(x)

    class ConditionalUnet1D(nn.Module):
        """diffusion_policy's ConditionalUnet1D with a global condition only (no local one).
        sample [1, T, action_dim] -> channels-first internally -> noise [1, T, action_dim]."""

        def __init__(self, input_dim: int, global_cond_dim: int):
            super().__init__()
            dims = [input_dim] + list(down_dims)
            cond_dim = step_embed_dim + global_cond_dim
            self.step_encoder = nn.Sequential(
                StepEmbedding(step_embed_dim),
                nn.Linear(step_embed_dim, 4 * step_embed_dim),
                nn.Mish(),
                nn.Linear(4 * step_embed_dim, step_embed_dim),
            )
            levels = list(zip(dims[:-1], dims[1:]))
            self.down = nn.ModuleList()
            for i, (c_in, c_out) in enumerate(levels):
                last = i == len(levels) - 1
                self.down.append(
                    nn.ModuleList(
                        [
                            FiLMResBlock(c_in, c_out, cond_dim),
                            FiLMResBlock(c_out, c_out, cond_dim),
                            nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
                        ]
                    )
                )
            mid = dims[-1]
            self.mid = nn.ModuleList(
                [FiLMResBlock(mid, mid, cond_dim), FiLMResBlock(mid, mid, cond_dim)]
            )
            # As in diffusion_policy: one up level per down level but the first (whose skip is not
            # used), each of them upsampling, so the horizon comes back to T.
            self.up = nn.ModuleList()
            for c_in, c_out in reversed(levels[1:]):
                self.up.append(
                    nn.ModuleList(
                        [
                            FiLMResBlock(2 * c_out, c_in, cond_dim),
                            FiLMResBlock(c_in, c_in, cond_dim),
                            nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
                        ]
                    )
                )
            self.final = nn.Sequential(
                Conv1dBlock(down_dims[0], down_dims[0]), nn.Conv1d(down_dims[0], input_dim, 1)
            )

        def forward(self, sample, timestep, global_cond):
            x = sample.permute(0, 2, 1)  # [1, action_dim, T]
            cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
            skips = []
            for res1, res2, downsample in self.down:
                x = res2(res1(x, cond), cond)
                skips.append(x)
                x = downsample(x)
            for res in self.mid:
                x = res(x, cond)
            for res1, res2, upsample in self.up:
                x = torch.cat([x, skips.pop()], dim=1)
                x = upsample(res2(res1(x, cond), cond))
            x = self.final(x)
            return x.permute(0, 2, 1)

    return PointNetEncoder(), ConditionalUnet1D(ACTION_DIM, COND_DIM)


# ----------------------------------------------------------------------------------------------
# Normalisation and DDIM (numpy, float32), as diffusion_policy / diffusers compute them.
# ----------------------------------------------------------------------------------------------


class MinMax:
    """LinearNormalizer `limits` mode: x' = x * scale + offset in float32; a dimension whose range
    is under RANGE_EPS (max == min) keeps scale 1 and is only shifted to the output's middle."""

    def __init__(self, lo, hi):
        lo = np.asarray(lo, dtype=np.float32)
        hi = np.asarray(hi, dtype=np.float32)
        rng = hi - lo
        flat = rng < RANGE_EPS
        safe = np.where(flat, OUT_MAX - OUT_MIN, rng).astype(np.float32)
        self.scale = ((OUT_MAX - OUT_MIN) / safe).astype(np.float32)
        self.offset = (OUT_MIN - self.scale * lo).astype(np.float32)
        self.scale[flat] = np.float32(1.0)
        self.offset[flat] = ((OUT_MAX + OUT_MIN) / np.float32(2.0) - lo[flat]).astype(np.float32)

    def normalize(self, x):
        return (np.asarray(x, dtype=np.float32) * self.scale + self.offset).astype(np.float32)

    def unnormalize(self, x):
        return ((np.asarray(x, dtype=np.float32) - self.offset) / self.scale).astype(np.float32)


def alphas_cumprod(num_train_timesteps: int) -> np.ndarray:
    """squaredcos_cap_v2 betas in float64 (diffusers' betas_for_alpha_bar), cast to float32; the
    cumulative product of 1 - beta accumulated in float32."""

    def abar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    t = num_train_timesteps
    betas = np.array(
        [min(1 - abar((i + 1) / t) / abar(i / t), 0.999) for i in range(t)], dtype=np.float64
    ).astype(np.float32)
    alphas = (np.float32(1.0) - betas).astype(np.float32)
    return np.cumprod(alphas, dtype=np.float32)


def ddim_timesteps() -> list[int]:
    ratio = SCHEDULER["num_train_timesteps"] // SCHEDULER["num_inference_steps"]
    n = SCHEDULER["num_inference_steps"]
    return [k * ratio + SCHEDULER["steps_offset"] for k in reversed(range(n))]


def ddim_step(abar: np.ndarray, eps: np.ndarray, t: int, x: np.ndarray) -> np.ndarray:
    """One deterministic DDIM step (eta = 0) from t to t - ratio, epsilon prediction, x0 clipped to
    [-1, 1], the network's eps in the direction term (diffusers)."""
    ratio = SCHEDULER["num_train_timesteps"] // SCHEDULER["num_inference_steps"]
    a_t = abar[t]
    a_prev = abar[t - ratio] if t - ratio >= 0 else np.float32(1.0)
    x0 = (x - np.sqrt(np.float32(1.0) - a_t) * eps) / np.sqrt(a_t)
    x0 = np.clip(x0, np.float32(-1.0), np.float32(1.0))
    out = np.sqrt(a_prev) * x0 + np.sqrt(np.float32(1.0) - a_prev) * eps
    assert out.dtype == np.float32
    return out


# ----------------------------------------------------------------------------------------------
# Golden inputs.
# ----------------------------------------------------------------------------------------------


def make_points(rng: np.random.Generator) -> np.ndarray:
    """A table-top scene per observation step: a wooden table plane (z = 0) under a red blob
    object that moves 5 mm per step; xyz in metres, rgb in [0, 1], points shuffled."""
    n_object = 300
    n_table = NUM_POINTS - n_object
    steps = []
    centre = np.array([0.52, 0.04, 0.045])
    for k in range(OBS_HORIZON):
        table = np.column_stack(
            [
                rng.uniform(0.25, 0.80, n_table),
                rng.uniform(-0.35, 0.35, n_table),
                rng.normal(0.0, 0.002, n_table),
            ]
        )
        table_rgb = np.clip(np.array([0.55, 0.40, 0.25]) + rng.normal(0, 0.03, (n_table, 3)), 0, 1)
        direction = rng.normal(size=(n_object, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        radius = 0.04 * (1 + rng.normal(0, 0.05, (n_object, 1)))
        c = centre + np.array([0.005 * k, 0.0, 0.0])
        blob = c + direction * radius * np.array([1.0, 0.8, 1.1])
        blob[:, 2] = np.maximum(blob[:, 2], 0.002)
        blob_rgb = np.clip(np.array([0.80, 0.12, 0.10]) + rng.normal(0, 0.04, (n_object, 3)), 0, 1)
        step = np.vstack([np.hstack([table, table_rgb]), np.hstack([blob, blob_rgb])])
        steps.append(step[rng.permutation(NUM_POINTS)])
    return np.stack(steps).astype(np.float32)


def make_low_dim(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A slowly moving robot state inside [min, max]: a base drawn in the middle 80 % of each
    range, small per-step drifts, wrist quaternions made unit where the range allows it."""
    lo = lo.astype(np.float64)
    hi = hi.astype(np.float64)
    span = hi - lo
    base = lo + span * rng.uniform(0.1, 0.9, LOW_DIM)
    rows = []
    for k in range(OBS_HORIZON):
        row = base + span * 0.01 * k * rng.uniform(-1, 1, LOW_DIM)
        for q in LOW_DIM_QUATS:
            v = row[list(q)]
            if np.all(lo[list(q)] <= -1) and np.all(hi[list(q)] >= 1) and np.linalg.norm(v) > 0:
                v = v / np.linalg.norm(v)
                row[list(q)] = v if v[0] >= 0 else -v
        rows.append(np.clip(row, lo, hi))
    return np.stack(rows).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Files.
# ----------------------------------------------------------------------------------------------


def to_json(value, indent: int = 0) -> str:
    """JSON with two-space indentation and lists of numbers kept on one line."""
    pad = "  " * (indent + 1)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{pad}{json.dumps(k)}: {to_json(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(value, list) and not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
    ):
        items = [f"{pad}{to_json(v, indent + 1)}" for v in value]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(value)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_stats(path: Path) -> dict:
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        fail(f"{path}: {e}")
    stats = {}
    for key, dims in (("action", ACTION_DIM), ("obs_low_dim", LOW_DIM)):
        entry = raw.get(key)
        if not isinstance(entry, dict):
            fail(f"{path}: no object `{key}` with `min` and `max`")
        out = {}
        for bound in ("min", "max"):
            values = entry.get(bound)
            if not isinstance(values, list) or len(values) != dims:
                fail(f"{path}: `{key}.{bound}` must be a list of {dims} numbers")
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                fail(f"{path}: `{key}.{bound}` has a value that is not a finite number")
            out[bound] = [float(v) for v in values]
        for d, (a, b) in enumerate(zip(out["min"], out["max"])):
            if np.float32(a) > np.float32(b):
                fail(f"{path}: `{key}` dimension {d}: min {a} > max {b}")
        stats[key] = out
    return stats


def check_onnx(onnx, path: Path, inputs: list, outputs: list) -> None:
    """The file's graph inputs and outputs are exactly `inputs`/`outputs`: (name, elem, shape)."""
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    if model.opset_import[0].version != OPSET:
        fail(f"{path.name}: opset {model.opset_import[0].version}, want {OPSET}")

    def describe(values):
        out = []
        for v in values:
            t = v.type.tensor_type
            dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in t.shape.dim]
            out.append((v.name, t.elem_type, dims))
        return out

    want_in = [(n, e, list(s)) for n, e, s in inputs]
    want_out = [(n, e, list(s)) for n, e, s in outputs]
    got_in = describe(model.graph.input)
    got_out = describe(model.graph.output)
    if got_in != want_in:
        fail(f"{path.name}: inputs {got_in}, want {want_in}")
    if got_out != want_out:
        fail(f"{path.name}: outputs {got_out}, want {want_out}")


def export(torch, module, args, path: Path, input_names, output_names) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=input_names,
            output_names=output_names,
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
        )


def median_seconds(fn, runs: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def human_bytes(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


# ----------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(
        description="Export dexflow's policy model directory (operators/policy/MODEL_FORMAT.md)."
    )
    parser.add_argument("--size", choices=sorted(SIZES), default="small")
    parser.add_argument("--down-dims", help="override the size's UNet down dims, e.g. 64,128,256")
    parser.add_argument(
        "--step-embed-dim", type=int, help="override the size's diffusion_step_embed_dim"
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="output directory (default: operators/policy/models/small, target/models/paper)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seeds the weights and golden inputs")
    parser.add_argument("--stats", type=Path, default=DEFAULT_STATS, help="normalisation ranges")
    parser.add_argument("--name", help="policy.json `name` (default: the size)")
    parser.add_argument("--no-golden", action="store_true", help="skip golden.json / golden.bin")
    parser.add_argument("--timing-runs", type=int, default=None, help="timed queries (median)")
    parser.add_argument("--tolerance", type=float, default=1e-5, help="onnxruntime vs torch")
    args = parser.parse_args()

    size = SIZES[args.size]
    down_dims = list(size["down_dims"])
    if args.down_dims:
        try:
            down_dims = [int(v) for v in args.down_dims.split(",")]
        except ValueError:
            fail(f"--down-dims {args.down_dims!r}: want comma-separated integers")
    step_embed_dim = args.step_embed_dim or size["diffusion_step_embed_dim"]
    if not down_dims or any(d <= 0 for d in down_dims):
        fail(f"--down-dims {down_dims}: want one or more positive channel counts")
    bad = [d for d in down_dims if d % N_GROUPS]
    if bad:
        fail(f"down dims {down_dims}: GroupNorm({N_GROUPS}) does not divide {bad}")
    if PRED_HORIZON % (2 ** (len(down_dims) - 1)):
        fail(f"{len(down_dims)} UNet levels halve the horizon {PRED_HORIZON} to a non-integer")
    if step_embed_dim < 4 or step_embed_dim % 2:
        fail(f"diffusion_step_embed_dim {step_embed_dim}: want an even number >= 4")
    out_dir = (args.out or DEFAULT_OUT[args.size]).resolve()
    name = args.name or args.size
    runs = args.timing_runs or (20 if sum(down_dims) <= 512 else 5)
    stats = load_stats(args.stats)

    try:
        import onnx
        import onnxruntime as ort
        import torch
    except ImportError as e:
        fail(f"{e}; install the export packages with `bash tools/setup.sh --export`")

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    encoder, noise_net = build_networks(torch, down_dims, step_embed_dim)
    encoder.eval()
    noise_net.eval()
    enc_params = sum(p.numel() for p in encoder.parameters())
    net_params = sum(p.numel() for p in noise_net.parameters())

    out_dir.mkdir(parents=True, exist_ok=True)
    enc_path = out_dir / "encoder.onnx"
    net_path = out_dir / "noise_net.onnx"
    f32, i64 = onnx.TensorProto.FLOAT, onnx.TensorProto.INT64

    with torch.no_grad():
        example_points = torch.zeros(OBS_HORIZON, NUM_POINTS, POINT_DIM)
        example_low = torch.zeros(OBS_HORIZON, LOW_DIM)
        export(
            torch, encoder, (example_points, example_low), enc_path,
            ["points", "low_dim"], ["global_cond"],
        )
        example_sample = torch.zeros(1, PRED_HORIZON, ACTION_DIM)
        example_t = torch.tensor([90], dtype=torch.int64)
        example_cond = torch.zeros(1, COND_DIM)
        export(
            torch, noise_net, (example_sample, example_t, example_cond), net_path,
            ["sample", "timestep", "global_cond"], ["noise_pred"],
        )
    check_onnx(
        onnx, enc_path,
        [("points", f32, [OBS_HORIZON, NUM_POINTS, POINT_DIM]), ("low_dim", f32, [OBS_HORIZON, LOW_DIM])],
        [("global_cond", f32, [1, COND_DIM])],
    )
    check_onnx(
        onnx, net_path,
        [
            ("sample", f32, [1, PRED_HORIZON, ACTION_DIM]),
            ("timestep", i64, [1]),
            ("global_cond", f32, [1, COND_DIM]),
        ],
        [("noise_pred", f32, [1, PRED_HORIZON, ACTION_DIM])],
    )

    policy = {
        "format": "dexflow-policy",
        "version": 1,
        "name": name,
        "description": (
            f"Untrained (random weights, torch.manual_seed({args.seed})) DexIL point-cloud diffusion "
            f"policy for numerics tests and latency: PointNet encoder ({enc_params} parameters) + "
            f"ConditionalUnet1D; normalisation from {args.stats.name}. "
            f"Written by tools/python/export_policy.py (torch {torch.__version__.split('+')[0]}, "
            f"onnx {onnx.__version__})."
        ),
        "obs_horizon": OBS_HORIZON,
        "pred_horizon": PRED_HORIZON,
        "action_horizon": ACTION_HORIZON,
        "action_dim": ACTION_DIM,
        "low_dim": LOW_DIM,
        "num_points": NUM_POINTS,
        "point_dim": POINT_DIM,
        "obs_feature_dim": OBS_FEATURE_DIM,
        "cond_dim": COND_DIM,
        "network": {
            "kind": "ConditionalUnet1D",
            "down_dims": down_dims,
            "kernel_size": KERNEL_SIZE,
            "n_groups": N_GROUPS,
            "diffusion_step_embed_dim": step_embed_dim,
            "parameters": net_params,
            "trained": False,
        },
        "scheduler": dict(SCHEDULER),
        "normalization": {
            "action": stats["action"],
            "obs_low_dim": stats["obs_low_dim"],
        },
        "files": {
            "encoder": {"path": enc_path.name, "sha256": sha256(enc_path)},
            "noise_net": {"path": net_path.name, "sha256": sha256(net_path)},
        },
    }
    (out_dir / "policy.json").write_text(to_json(policy) + "\n")

    # onnxruntime, single thread, CPU: the goldens, the comparison with torch, the timing.
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    providers = ["CPUExecutionProvider"]
    enc_sess = ort.InferenceSession(str(enc_path), opts, providers=providers)
    net_sess = ort.InferenceSession(str(net_path), opts, providers=providers)

    rng = np.random.default_rng(args.seed)
    obs_norm = MinMax(stats["obs_low_dim"]["min"], stats["obs_low_dim"]["max"])
    act_norm = MinMax(stats["action"]["min"], stats["action"]["max"])
    points = make_points(rng)
    low_dim_raw = make_low_dim(
        rng,
        np.array(stats["obs_low_dim"]["min"], dtype=np.float32),
        np.array(stats["obs_low_dim"]["max"], dtype=np.float32),
    )
    low_dim = obs_norm.normalize(low_dim_raw)
    noise = rng.standard_normal((1, PRED_HORIZON, ACTION_DIM)).astype(np.float32)

    (global_cond,) = enc_sess.run(None, {"points": points, "low_dim": low_dim})
    abar = alphas_cumprod(SCHEDULER["num_train_timesteps"])
    timesteps = ddim_timesteps()

    def denoise(cond):
        x = noise.copy()
        xs, epss = [], []
        for t in timesteps:
            (eps,) = net_sess.run(
                None,
                {"sample": x, "timestep": np.array([t], dtype=np.int64), "global_cond": cond},
            )
            epss.append(eps)
            x = ddim_step(abar, eps, t, x)
            xs.append(x)
        return xs, epss

    samples, epss = denoise(global_cond)

    # onnxruntime against torch: the encoder, and the noise net at every (x_t, t) of the run above.
    def max_diff(a, b):
        return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))

    with torch.no_grad():
        torch_cond = encoder(torch.from_numpy(points), torch.from_numpy(low_dim)).numpy()
        enc_diff = max_diff(torch_cond, global_cond)
        net_diff, net_scale = 0.0, 0.0
        x_in = [noise] + samples[:-1]
        for x, t, eps in zip(x_in, timesteps, epss):
            ref = noise_net(
                torch.from_numpy(x), torch.tensor([t], dtype=torch.int64),
                torch.from_numpy(global_cond),
            ).numpy()
            net_diff = max(net_diff, max_diff(ref, eps))
            net_scale = max(net_scale, float(np.max(np.abs(ref))))
    enc_scale = float(np.max(np.abs(torch_cond)))
    say(
        f"onnxruntime vs torch: encoder max |diff| {enc_diff:.3g} (output max |value| {enc_scale:.3g}), "
        f"noise net max |diff| {net_diff:.3g} over {len(timesteps)} timesteps (output max |value| "
        f"{net_scale:.3g})"
    )
    for what, diff, scale in (("encoder", enc_diff, enc_scale), ("noise net", net_diff, net_scale)):
        if not diff <= args.tolerance * (1 + scale):
            fail(
                f"onnxruntime's {what} differs from torch by {diff:.3g} "
                f"(> {args.tolerance:g} * (1 + {scale:.3g}))"
            )

    golden_json, golden_bin = out_dir / "golden.json", out_dir / "golden.bin"
    if args.no_golden:
        for stale in (golden_json, golden_bin):
            if stale.exists():
                stale.unlink()
                say(f"removed stale {stale}")
    else:
        action = act_norm.unnormalize(samples[-1][0])
        arrays = [
            ("points", points),
            ("low_dim_raw", low_dim_raw),
            ("low_dim", low_dim),
            ("global_cond", global_cond),
            ("noise", noise),
            ("eps_first", epss[0]),
            ("samples", np.concatenate(samples, axis=0)),
            ("action", action),
        ]
        expected = {
            "points": [OBS_HORIZON, NUM_POINTS, POINT_DIM],
            "low_dim_raw": [OBS_HORIZON, LOW_DIM],
            "low_dim": [OBS_HORIZON, LOW_DIM],
            "global_cond": [1, COND_DIM],
            "noise": [1, PRED_HORIZON, ACTION_DIM],
            "eps_first": [1, PRED_HORIZON, ACTION_DIM],
            "samples": [SCHEDULER["num_inference_steps"], PRED_HORIZON, ACTION_DIM],
            "action": [PRED_HORIZON, ACTION_DIM],
        }
        index, offset, blobs = {}, 0, []
        for key, array in arrays:
            if list(array.shape) != expected[key] or array.dtype != np.float32:
                fail(f"golden `{key}`: {array.dtype} {list(array.shape)}, want float32 {expected[key]}")
            if not np.all(np.isfinite(array)):
                fail(f"golden `{key}` has a value that is not finite")
            index[key] = {"offset": offset, "shape": list(array.shape)}
            blobs.append(array.astype("<f4").tobytes())
            offset += array.size
        golden_bin.write_bytes(b"".join(blobs))
        golden_json.write_text(to_json({"seed": args.seed, "arrays": index}) + "\n")

    # Timing: encoder once + 10 noise-net calls (+ the numpy DDIM steps), single thread.
    feeds_t = [np.array([t], dtype=np.int64) for t in timesteps]

    def one_encoder():
        enc_sess.run(None, {"points": points, "low_dim": low_dim})

    def one_net():
        net_sess.run(None, {"sample": noise, "timestep": feeds_t[0], "global_cond": global_cond})

    def query():
        (cond,) = enc_sess.run(None, {"points": points, "low_dim": low_dim})
        x = noise
        for t, tt in zip(timesteps, feeds_t):
            (eps,) = net_sess.run(None, {"sample": x, "timestep": tt, "global_cond": cond})
            x = ddim_step(abar, eps, t, x)
        return x

    t_enc = median_seconds(one_encoder, runs)
    t_net = median_seconds(one_net, runs)
    t_query = median_seconds(query, runs)

    enc_bytes, net_bytes = enc_path.stat().st_size, net_path.stat().st_size
    say(f"wrote {out_dir} (name {name!r}, seed {args.seed}, stats {args.stats})")
    say(
        f"encoder: {enc_params:,} parameters, {human_bytes(enc_bytes)}; noise net "
        f"(down dims {down_dims}, step embed {step_embed_dim}): {net_params:,} parameters, "
        f"{human_bytes(net_bytes)}; ONNX total {human_bytes(enc_bytes + net_bytes)}"
    )
    say(
        f"onnxruntime {ort.__version__}, 1 thread, median of {runs}: encoder {t_enc * 1e3:.2f} ms, "
        f"noise net {t_net * 1e3:.2f} ms, 10-step query (encoder + 10 noise-net calls) "
        f"{t_query * 1e3:.1f} ms"
    )
    if not args.no_golden:
        a = np.abs(samples[-1])
        say(
            f"goldens: x_0 in [{samples[-1].min():.3f}, {samples[-1].max():.3f}] "
            f"({int(np.sum(a >= 0.999))} of {a.size} at the clip), golden.bin "
            f"{human_bytes(golden_bin.stat().st_size)}"
        )


if __name__ == "__main__":
    main()
