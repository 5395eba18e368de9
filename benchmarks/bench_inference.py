"""ResPEL inference speed on the CPU, as a fraction of this machine's dense matmul rate.

For each configuration (preset x joints x N x batch) a fresh subprocess builds the network
(random weights: speed does not depend on them), runs one warm-up forward (its peak memory is
measured: VmHWM reset through /proc/self/clear_refs, else ru_maxrss), then alternates timed
forwards with timed fp32 matmuls of the model's own dominant shape, (B*N, K) x (K, K), and takes
the best of each, so both see the same machine load. The figure is

    fraction = (model FLOPs / forward time) / (matmul FLOPs / matmul time)

with the model's FLOPs counted analytically: 2 x the multiply-adds of every per-point matmul
(the 27 PELs, the projection shortcut, both heads). Batch norm, sigmoid, the max over points and
the vote are extra work not counted. A 1024x512x512 matmul is timed too, as a fixed reference.

Then the variants at the headline configuration (paper preset, 21 joints, N = 1024, batch 32)
say what helped: the layer-by-layer reference path (the code before the folded inference path,
``ResPELNet.fused_inference = False``), no_grad vs inference_mode, the folded network untiled
and in tiles of several sizes, torch.compile (inductor) of both, onnxruntime on the exported
graph (outputs compared), OpenMP's wait policy and one thread.

Threads: ``torch.set_num_threads(--threads)`` (2, this machine's cores). By default the workers
run with ``OMP_WAIT_POLICY=PASSIVE``: on a machine shared with other jobs, OpenMP threads that
spin at every barrier make each of the model's parallel regions wait for a descheduled thread.
The variants measure the default policy too, on the machine as it is and under a controlled
load (two busy processes started next to the worker).

Usage:
    .venv/bin/python benchmarks/bench_inference.py [--quick] [--threads 2] [--json OUT]

Prints the figures; asserts nothing. ``benchmarks/run_all.py`` collects ``--json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HEADLINE = {"preset": "paper", "joints": 21, "n": 1024, "batch": 32}
PRESETS = ("paper", "paper-detection", "512", "512-detection")
POINTS = (256, 512, 1024, 2048)
BATCHES = (1, 32)
JOINTS = (21, 14)
TARGET_FRACTION = 0.60
#: Seconds of timed forwards per configuration (at least 2, at most 12 forwards).
BUDGET_S = 8.0
#: ... and for the headline configuration and its variants (more tries: the machine is shared).
HEADLINE_BUDGET_S = 40.0


# --- the worker (one configuration, in its own process) -----------------------------------------
def _rss_kb() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # resets VmHWM to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def _peak_kb(reset_ok: bool) -> int:
    if reset_ok:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def model_flops(params: dict, joints: int, points: int) -> float:
    """2 x multiply-adds of the per-point matmuls for ``points`` points (all frames)."""
    from handbench.estimators.respel import NUM_PELS

    k, j = int(params["width"]), 3 * joints
    hidden = int(params.get("head_hidden", 0))
    per = 3 * k + (NUM_PELS - 1) * k * k + (3 * k if k != 3 else 0)

    def head(out):
        return k * hidden + hidden * out if hidden else k * out

    per_point_out = j * int(params["num_bins"]) if params["version"] == "detection" else j
    per += head(j) + head(per_point_out)
    return 2.0 * per * points


def _best(fn, reps):
    """Best wall time of ``reps`` calls, and the smallest process CPU time (all threads)."""
    best = cpu = math.inf
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return best, cpu


def worker(cfg: dict) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(int(cfg["threads"]))
    from handbench.estimators.respel import ResPEL

    if cfg["path"] == "layout":
        return matmul_layouts(cfg)
    torch.manual_seed(0)
    est = ResPEL.from_preset(cfg["preset"])
    params = {**ResPEL.default_params(), **ResPEL.presets[cfg["preset"]]}
    net = est._build_network(cfg["joints"]).eval()
    b, n, k = cfg["batch"], cfg["n"], int(params["width"])
    rng = np.random.default_rng(0)
    points_np = rng.normal(0.0, 0.3, (b, n, 3)).astype(np.float32)
    points = torch.from_numpy(points_np)
    path = cfg["path"]
    grad_ctx = torch.no_grad if cfg.get("grad") == "no_grad" else torch.inference_mode
    out = {"torch_threads": torch.get_num_threads()}

    rss_before = _rss_kb()
    reset_ok = _reset_peak()
    t0 = time.perf_counter()
    if path == "reference":
        net.fused_inference = False

        def forward():
            return net(points)
    elif path == "folded":
        tile = cfg.get("tile_rows")
        with torch.no_grad():
            folded = net.folded()

        def forward():
            if tile is None:  # what predict runs: the dispatch in ResPELNet.forward
                return net(points)
            return folded.forward_tiled(points, tile_rows=tile)
    elif path == "plain":
        with torch.no_grad():
            folded = net.folded()

        def forward():
            return folded(points)
    elif path in ("compile-reference", "compile-plain"):
        if path == "compile-reference":
            net.fused_inference = False
            target = net
        else:
            with torch.no_grad():
                target = net.folded()
        compiled = torch.compile(target, dynamic=False)

        def forward():
            return compiled(points)
    elif path == "autocast-bf16":  # the reference layers under bfloat16 autocast (AMX)
        net.fused_inference = False

        def forward():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return net(points)
    elif path == "onnx":
        from handbench.estimators.export import export_onnx, onnx_session

        est.network_, est.num_joints_, est.layout_, est.history_ = net, cfg["joints"], None, []
        with tempfile.TemporaryDirectory() as tmp:
            onnx_path = export_onnx(est, Path(tmp) / "m.onnx", num_points=n)
            out["export_s"] = time.perf_counter() - t0
            session = onnx_session(onnx_path, threads=cfg["threads"])
        feed = {"points": points_np}

        def forward():
            return session.run(["joints"], feed)
    else:
        raise ValueError(path)
    out["prepare_s"] = time.perf_counter() - t0

    with grad_ctx():
        t1 = time.perf_counter()
        first = forward()
        out["first_s"] = time.perf_counter() - t1
        out["peak_rss_mb"] = _peak_kb(reset_ok) / 1024
        out["forward_peak_mb"] = max(0.0, _peak_kb(reset_ok) - rss_before) / 1024
        out["peak_method"] = "VmHWM after clear_refs" if reset_ok else "ru_maxrss"
        if path == "onnx":  # same inputs through torch (the folded network, predict's path)
            ref = net(points)["joints"].numpy()
            out["max_abs_diff_vs_torch"] = float(np.abs(first[0] - ref).max())
        if path == "autocast-bf16":
            net.fused_inference = True
            ref = net(points)["joints"]
            out["max_abs_diff_vs_fp32"] = float((first["joints"].float() - ref).abs().max())
            ab, wb = torch.randn(b * n, k).bfloat16(), torch.randn(k, k).bfloat16()
            t_bf = _best(lambda: ab @ wb, 3)[0]
            out["bf16_matmul_gflops"] = 2.0 * b * n * k * k / t_bf / 1e9
            del ab, wb
        del first
        a = torch.randn(b * n, k)
        w = torch.randn(k, k)
        c = torch.empty(b * n, k)
        a_ref, w_ref, c_ref = torch.randn(1024, 512), torch.randn(512, 512), torch.empty(1024, 512)
        torch.mm(a, w, out=c)
        budget = cfg.get("budget_s", BUDGET_S)
        reps = int(min(12, max(2, budget // max(out["first_s"], 1e-3))))
        t_model = t_mm = t_ref = c_model = c_mm = math.inf
        for _ in range(reps):  # interleaved: both see the same load
            wall, cpu = _best(forward, 1)
            t_model, c_model = min(t_model, wall), min(c_model, cpu)
            wall, cpu = _best(lambda: torch.mm(a, w, out=c), 2)
            t_mm, c_mm = min(t_mm, wall), min(c_mm, cpu)
            t_ref = min(t_ref, _best(lambda: torch.mm(a_ref, w_ref, out=c_ref), 3)[0])
    flops = model_flops(params, cfg["joints"], b * n)
    mm_flops = 2.0 * b * n * k * k
    mm_rate = mm_flops / t_mm
    out.update(
        {
            "reps": reps,
            # Per CPU-second (all threads): insensitive to time lost to other processes, blind
            # to threads left idle (see "cpu_per_wall").
            "fraction_cpu_time": (flops / c_model) / (mm_flops / c_mm),
            "cpu_per_wall": c_model / t_model,
            "forward_s": t_model,
            "ms_per_frame": 1e3 * t_model / b,
            "frames_per_s": b / t_model,
            "model_gflop": flops / 1e9,
            "model_gflops": flops / t_model / 1e9,
            "matmul_gflops": mm_rate / 1e9,
            "fraction": flops / t_model / mm_rate,
            "ref_matmul_gflops": 2.0 * 1024 * 512 * 512 / t_ref / 1e9,
            "fraction_of_ref": flops / t_model / (2.0 * 1024 * 512 * 512 / t_ref),
        }
    )
    return out


def matmul_layouts(cfg: dict) -> dict:
    """fp32 matmul rates of the model's (B*N, K) x (K, K) for several weight layouts."""
    import torch

    from handbench.estimators.respel import ResPEL

    rows, k = cfg["batch"] * cfg["n"], int(ResPEL.presets[cfg["preset"]]["width"])
    a, w = torch.randn(rows, k), torch.randn(k, k)
    w_col = w.t().contiguous().t()  # the same matrix, column-major
    w_lin = w.t().contiguous()  # (out, in), as nn.Linear stores it
    c = torch.empty(rows, k)
    cases = {
        "mm, W row-major, out=": lambda: torch.mm(a, w, out=c),
        "mm, W column-major, out=": lambda: torch.mm(a, w_col, out=c),
        "mm, W row-major, new output": lambda: torch.mm(a, w),
        "F.linear (W as nn.Linear holds it)": lambda: torch.nn.functional.linear(a, w_lin),
    }
    best = dict.fromkeys(cases, math.inf)
    for _ in range(4):
        for name, fn in cases.items():
            best[name] = min(best[name], _best(fn, 1)[0])
    return {"layout_gflops": {name: 2.0 * rows * k * k / t / 1e9 for name, t in best.items()}}


# --- the driver ---------------------------------------------------------------------------------
def run_config(cfg: dict, policy: str) -> dict:
    env = dict(os.environ)
    if policy == "passive":
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    elif policy == "default":
        env.pop("OMP_WAIT_POLICY", None)
    if cfg["path"].startswith("compile"):
        env["TORCHINDUCTOR_FORCE_DISABLE_CACHES"] = "1"  # time a cold compilation
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(cfg)]
    # A controlled stand-in for other jobs on the machine: busy processes, one per core asked.
    spin = "import time\nt = time.time()\nwhile time.time() - t < 600: pass"
    spinners = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(cfg.get("busy", 0))]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    finally:
        for sp in spinners:
            sp.kill()
            sp.wait()
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        return {**cfg, "policy": policy, "error": " | ".join(tail) or f"exit {proc.returncode}"}
    return {**cfg, "policy": policy, **json.loads(lines[-1][len("RESULT ") :])}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _row(r: dict) -> str:
    if "error" in r:
        return f"{r['preset']:>15} {r['joints']:>3} {r['n']:>5} {r['batch']:>3}  ERROR {r['error']}"
    return (
        f"{r['preset']:>15} {r['joints']:>3} {r['n']:>5} {r['batch']:>3} "
        f"{r['ms_per_frame']:>9.2f} {r['frames_per_s']:>8.2f} {r['peak_rss_mb']:>8.0f} "
        f"{r['forward_peak_mb']:>8.0f} {r['model_gflops']:>7.1f} {r['matmul_gflops']:>7.1f} "
        f"{r['fraction']:>6.0%}"
    )


HEADER = (
    f"{'preset':>15} {'J':>3} {'N':>5} {'B':>3} {'ms/frame':>9} {'frames/s':>8} "
    f"{'peak MB':>8} {'fwd MB':>8} {'GFLOP/s':>7} {'mm GF/s':>7} {'frac':>6}"
)


def variants(threads: int) -> list[tuple[str, dict, str]]:
    """(label, config, OpenMP policy) at the headline configuration (and a few at batch 1)."""
    h = {**HEADLINE, "threads": threads, "budget_s": HEADLINE_BUDGET_S / 2}
    b1 = {**h, "batch": 1}
    one = {**h, "threads": 1}
    out = [
        (
            "reference (layer by layer), no_grad: before",
            {**h, "path": "reference", "grad": "no_grad"},
            "passive",
        ),
        ("reference, inference_mode", {**h, "path": "reference"}, "passive"),
        ("folded, plain (untiled, out-of-place)", {**h, "path": "plain"}, "passive"),
        ("folded, in place, untiled", {**h, "path": "folded", "tile_rows": 1 << 30}, "passive"),
    ]
    for rows in (256, 512, 1024, 2048, 4096):
        out.append(
            (f"folded, tiles of {rows} rows", {**h, "path": "folded", "tile_rows": rows}, "passive")
        )
    out.append(("folded, default tiles (predict's path)", {**h, "path": "folded"}, "passive"))
    out += [
        ("torch.compile(reference)", {**h, "path": "compile-reference"}, "passive"),
        ("torch.compile(folded plain)", {**h, "path": "compile-plain"}, "passive"),
        ("onnxruntime (folded export)", {**h, "path": "onnx"}, "passive"),
        ("bfloat16 autocast (reference layers, AMX)", {**h, "path": "autocast-bf16"}, "passive"),
        ("reference, default OpenMP wait policy", {**h, "path": "reference"}, "default"),
        ("folded (default), default OpenMP wait policy", {**h, "path": "folded"}, "default"),
        ("under 2 busy processes: folded, passive", {**h, "path": "folded", "busy": 2}, "passive"),
        (
            "under 2 busy processes: folded, default OpenMP wait policy",
            {**h, "path": "folded", "busy": 2},
            "default",
        ),
        (
            "under 2 busy processes: reference, passive",
            {**h, "path": "reference", "busy": 2},
            "passive",
        ),
        (
            "under 2 busy processes: reference, default OpenMP wait policy",
            {**h, "path": "reference", "busy": 2},
            "default",
        ),
        ("reference, 1 thread", {**one, "path": "reference"}, "passive"),
        ("folded (default), 1 thread", {**one, "path": "folded"}, "passive"),
        (
            "folded, in place, untiled, 1 thread",
            {**one, "path": "folded", "tile_rows": 1 << 30},
            "passive",
        ),
        ("batch 1: reference", {**b1, "path": "reference"}, "passive"),
        ("batch 1: folded (default)", {**b1, "path": "folded"}, "passive"),
        ("batch 1: onnxruntime", {**b1, "path": "onnx"}, "passive"),
        ("batch 1: torch.compile(folded plain)", {**b1, "path": "compile-plain"}, "passive"),
        ("matmul weight layouts (no model)", {**h, "path": "layout"}, "passive"),
    ]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="paper preset, 21 joints only")
    parser.add_argument("--no-variants", action="store_true")
    parser.add_argument("--no-grid", action="store_true")
    parser.add_argument(
        "--omp-wait-policy", choices=["passive", "default", "inherit"], default="passive"
    )
    parser.add_argument("--json", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(worker(json.loads(args.worker))), flush=True)
        return

    import numpy as np
    import torch
    from run_all import machine_info

    machine = machine_info()
    load_start = _load()
    print(
        f"ResPEL inference on {machine['cpu']} ({machine['cores']} cores), torch "
        f"{torch.__version__}, numpy {np.__version__}, {args.threads} threads, OMP wait "
        f"policy {args.omp_wait_policy}; load average {load_start}"
    )
    grid = []
    if not args.no_grid:
        presets = ("paper",) if args.quick else PRESETS
        joints = (21,) if args.quick else JOINTS
        print(HEADER)
        for preset in presets:
            for j in joints:
                for n in POINTS:
                    for b in BATCHES:
                        cfg = {
                            "preset": preset,
                            "joints": j,
                            "n": n,
                            "batch": b,
                            "threads": args.threads,
                            "path": "folded",
                        }
                        if all(cfg[k] == v for k, v in HEADLINE.items()):
                            cfg["budget_s"] = HEADLINE_BUDGET_S  # the target's figure
                        r = run_config(cfg, args.omp_wait_policy)
                        r["load"] = _load()
                        grid.append(r)
                        print(_row(r), flush=True)
    var_rows = []
    if not args.no_variants:
        print(f"\nwhat helped, at {HEADLINE} (label: ms/frame, fraction of the matmul rate)")
        for label, cfg, policy in variants(args.threads):
            r = run_config(cfg, policy)
            r["label"], r["load"] = label, _load()
            var_rows.append(r)
            if "error" in r:
                print(f"  {label:<48} ERROR {r['error']}", flush=True)
                continue
            if "layout_gflops" in r:
                shown = ", ".join(f"{k} {v:.0f}" for k, v in r["layout_gflops"].items())
                print(f"  {label:<48} GFLOP/s: {shown}", flush=True)
                continue
            extra = ""
            if "max_abs_diff_vs_torch" in r:
                extra = (
                    f"  export {r['export_s']:.1f} s, max |onnx - torch| "
                    f"{r['max_abs_diff_vs_torch']:.1e}"
                )
            if r["path"].startswith("compile"):
                extra = f"  compile + first call {r['first_s']:.1f} s"
            if "bf16_matmul_gflops" in r:
                extra = (
                    f"  bf16 matmul {r['bf16_matmul_gflops']:.0f} GFLOP/s, max |bf16 - fp32| "
                    f"{r['max_abs_diff_vs_fp32']:.1e} (normalised units)"
                )
            print(
                f"  {label:<48} B={r['batch']:<2} {r['ms_per_frame']:8.2f} ms/frame "
                f"{r['fraction']:5.0%}  (matmul {r['matmul_gflops']:.0f} GFLOP/s, "
                f"peak {r['peak_rss_mb']:.0f} MB){extra}",
                flush=True,
            )
    load_end = _load()
    head = next(
        (
            r
            for r in grid
            if "error" not in r
            and r["path"] == "folded"
            and all(r[k] == v for k, v in HEADLINE.items())
        ),
        next((r for r in var_rows if "predict's path" in r.get("label", "")), None),
    )
    if head is not None:
        verdict = "PASS" if head["fraction"] >= TARGET_FRACTION else "FAIL"
        print(
            f"\nheadline: {head['ms_per_frame']:.1f} ms/frame, {head['fraction']:.0%} of the "
            f"matmul rate (target >= {TARGET_FRACTION:.0%}): {verdict}; the paper reports "
            "10.7 ms (regression) / 12.5 ms (detection) per frame at 1024 points on a GTX "
            "1060 GPU; there is no GPU here."
        )
    print(f"load average at the end {load_end}")
    if args.json:
        doc = {
            "benchmark": "inference",
            "command": "benchmarks/bench_inference.py "
            + " ".join(
                a for a in sys.argv[1:] if not a.startswith("--json") and a != str(args.json)
            ),
            "machine": machine,
            "load_start": load_start,
            "load_end": load_end,
            "threads": args.threads,
            "omp_wait_policy": args.omp_wait_policy,
            "headline": head,
            "target_fraction": TARGET_FRACTION,
            "grid": grid,
            "variants": var_rows,
        }
        args.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    main()
