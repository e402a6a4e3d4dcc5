"""Speed of the learned pipeline on a 1024 x 1024 pair: seconds per megapixel end to end and per
stage (features, similarity, SGM), fp32 and int8 against NCC, and the feature extractor's
multiply-add rate against this machine's float32 floor (a large NumPy matrix product).

Run: ``python -m benchmarks.learned_speed [--size 1024] [--model msaff] [--repeats 2]`` (needs onnx, from the
training or bench extra, to count the graph's multiply-adds).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from service.inference import registry, sessions
from service.pipeline.matcher import MatchResult, match
from service.synthetic import random_dot_scene


def float32_floor(n: int = 2048, repeats: int = 5) -> float:
    """Multiply-adds per second of float32 matrix products (NumPy's BLAS, all its threads)."""
    rng = np.random.default_rng(0)
    a, b = rng.random((n, n), np.float32), rng.random((n, n), np.float32)
    out = np.empty((n, n), np.float32)
    np.matmul(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        np.matmul(a, b, out=out)
        best = min(best, time.perf_counter() - t)
    return n**3 / best


def macs_per_pixel(path, size: int = 256) -> float:
    """Multiply-adds of the graph's Conv, MatMul and Gemm nodes per input pixel.

    The shapes are those of a real run on a ``size`` x ``size`` input (every operand of those
    nodes made a graph output, optimisations off), not of ONNX shape inference: the graph's
    Resize nodes take their sizes from Shape arithmetic, which inference leaves unknown, and a
    count based on it silently dropped every node after a Resize (the coarse scales and the head:
    223.5 instead of 412.8 kMAC per pixel for MS-AFF).
    """
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(path))
    graph = model.graph
    nodes = [n for n in graph.node if n.op_type in ("Conv", "MatMul", "Gemm")]
    known = {w.name: list(w.dims) for w in graph.initializer}
    wanted = {name for n in nodes for name in list(n.input[:2]) + [n.output[0]] if name not in known}
    present = {o.name for o in graph.output}
    for name in sorted(wanted - present):
        graph.output.append(onnx.ValueInfoProto(name=name))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    x = np.zeros((1, 1, size, size), np.float32)
    names = [o.name for o in sess.get_outputs()]
    shapes = dict(known)
    shapes.update({k: list(v.shape) for k, v in zip(names, sess.run(None, {sess.get_inputs()[0].name: x}))})
    total = 0
    for node in nodes:
        if node.op_type == "Conv":
            w = shapes[node.input[1]]  # (Cout, Cin / groups, kh, kw)
            total += int(np.prod(shapes[node.output[0]])) * int(np.prod(w[1:]))
        else:  # (..., m, k) x (k, n): k multiply-adds per output element
            a = shapes[node.input[0]]
            trans_a = any(at.name == "transA" and at.i for at in node.attribute)
            total += int(np.prod(shapes[node.output[0]])) * int(a[0] if trans_a else a[-1])
    return total / (size * size)


def feature_rate(path, size: int, threads: int, repeats: int = 3) -> float:
    sess = sessions.get_session(path, threads)
    x = np.random.default_rng(1).standard_normal((1, 1, size, size)).astype(np.float32)
    name = sess.get_inputs()[0].name
    sessions.run(sess, {name: x})
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        sessions.run(sess, {name: x})
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--model", default="msaff")
    ap.add_argument("--disp-min", type=int, default=-48)
    ap.add_argument("--disp-max", type=int, default=63)
    ap.add_argument("--repeats", type=int, default=2, help="rounds of the end-to-end runs; each method's best counts")
    ap.add_argument(
        "--methods",
        nargs="*",
        default=None,
        help="end-to-end methods as MODEL[/SIMILARITY][@PRECISION][:LEVELS] (default: ncc, the model's "
        "cosine fp32 and int8 at the paper's split, fused at the paper's split and at full resolution "
        "only when it ships them); ratios are against MODEL/cosine:paper (the pipeline before the card "
        "named default levels), else the first MODEL/cosine or MODEL given",
    )
    args = ap.parse_args()
    threads = len(os.sched_getaffinity(0))
    card = registry.get(args.model)
    floor = float32_floor()
    macs = macs_per_pixel(card.features)
    mp = args.size * args.size / 1e6
    print(f"machine float32 floor: {floor / 1e9:.1f} GMAC/s ({2 * floor / 1e9:.1f} GFLOP/s), {threads} threads")
    print(
        f"{args.model}: {macs / 1e3:.0f} kMAC per pixel; floor time {macs * args.size**2 / floor:.2f} s for "
        f"{args.size}x{args.size}"
    )
    for precision in ("fp32", "int8"):
        path = card.features_for(precision)
        t = feature_rate(path, args.size, threads)
        rate = macs * args.size**2 / t
        print(
            f"  features {precision}: {t:.2f} s per {args.size}^2 image = {rate / 1e9:.1f} GMAC/s"
            + (
                f", {rate / floor:.2f} of the float32 floor"
                if precision == "fp32"
                else f" (fp32-equivalent), {rate / floor:.2f} of the float32 floor"
            )
        )
    s = random_dot_scene(args.size, seed=3, depth=3.0)
    ok = ~s.occluded
    from benchmarks.eval_middlebury import parse_spec

    methods = args.methods or (
        ["ncc", f"{args.model}/cosine:paper", f"{args.model}/cosine@int8:paper"]
        + ([f"{args.model}/fused:paper", f"{args.model}/fused:0"] if card.fusion else [])
        + [f"{m}:{levels}" for m in card.moved.values() for levels in ("paper", "0")]
    )
    print(
        f"end to end, {args.size}x{args.size} random-dot pair, range {args.disp_min}..{args.disp_max} "
        "(features of both views and both matching directions; stage times are summed over the two "
        "views, which run in two threads):"
    )
    # the methods run in turn, ``--repeats`` rounds: each one's best run is its time, so that a
    # busy moment of a shared machine does not land on one method only
    best: dict[str, tuple[float, MatchResult]] = {}
    seen: dict[str, list[float]] = {spec: [] for spec in methods}
    for _ in range(args.repeats):
        for spec in methods:
            cfg = parse_spec(spec)
            t = time.perf_counter()
            r = match(s.left, s.right, args.disp_min, args.disp_max, config=cfg)
            total = time.perf_counter() - t
            seen[spec].append(total)
            if spec not in best or total < best[spec][0]:
                best[spec] = (total, r)
    base_spec = next((m for m in (f"{args.model}/cosine:paper", f"{args.model}/cosine", args.model) if m in best), None)
    base = best[base_spec][0] if base_spec else None
    for spec in methods:
        total, r = best[spec]
        d1 = 100.0 * float((np.abs(r.disparity - s.disparity)[ok] > 1).mean())
        stages = {k: v / mp for k, v in r.timings.items() if v > 0.005}
        ratio = f"  {total / base:4.2f}x {base_spec}" if base else ""
        runs = "/".join(f"{v / mp:.1f}" for v in seen[spec])
        print(
            f"  {spec:<20} {total / mp:6.2f} s/MP (runs {runs})  D1 {d1:5.2f}%{ratio}  per stage s/MP: "
            + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()),
            flush=True,
        )


if __name__ == "__main__":
    main()
