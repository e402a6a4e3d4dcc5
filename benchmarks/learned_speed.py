"""Speed of the learned pipeline on a 1024 x 1024 pair: seconds per megapixel end to end and per
stage (features, similarity, SGM), fp32 and int8 against NCC, and the feature extractor's
multiply-add rate against this machine's float32 floor (a large NumPy matrix product).

Run: ``python -m benchmarks.learned_speed [--size 1024] [--model msaff]`` (needs onnx, from the
training or bench extra, to count the graph's multiply-adds).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from service.inference import registry, sessions
from service.pipeline.matcher import MatchConfig, match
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
    """Multiply-adds of the graph's Conv, MatMul and Gemm nodes per input pixel, by shape inference."""
    import onnx
    from onnx import numpy_helper, shape_inference

    model = onnx.load(str(path))
    inp = model.graph.input[0].type.tensor_type.shape
    for dim, value in zip(inp.dim, (1, 1, size, size)):
        dim.ClearField("dim_param")
        dim.dim_value = value
    model = shape_inference.infer_shapes(model)
    shapes = {}
    for vi in list(model.graph.value_info) + list(model.graph.output) + list(model.graph.input):
        shapes[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    for w in model.graph.initializer:
        shapes[w.name] = list(w.dims)
    for node in model.graph.node:
        if node.op_type == "Constant":
            shapes[node.output[0]] = list(numpy_helper.to_array(node.attribute[0].t).shape)
    total = 0
    for node in model.graph.node:
        if node.op_type == "Conv":
            w = shapes[node.input[1]]  # (Cout, Cin / groups, kh, kw)
            out = shapes[node.output[0]]
            total += int(np.prod(out)) * int(np.prod(w[1:]))
        elif node.op_type in ("MatMul", "Gemm"):
            a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
            if a and b:
                total += int(np.prod(a)) * int(b[-1])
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
    args = ap.parse_args()
    threads = len(os.sched_getaffinity(0))
    card = registry.get(args.model)
    floor = float32_floor()
    macs = macs_per_pixel(card.features)
    mp = args.size * args.size / 1e6
    print(f"machine float32 floor: {floor / 1e9:.1f} GMAC/s ({2 * floor / 1e9:.1f} GFLOP/s), {threads} threads")
    print(f"{args.model}: {macs / 1e3:.0f} kMAC per pixel; floor time {macs * args.size**2 / floor:.2f} s for "
          f"{args.size}x{args.size}")
    for precision in ("fp32", "int8"):
        path = card.features_for(precision)
        t = feature_rate(path, args.size, threads)
        rate = macs * args.size**2 / t
        print(f"  features {precision}: {t:.2f} s per {args.size}^2 image = {rate / 1e9:.1f} GMAC/s"
              + (f", {rate / floor:.2f} of the float32 floor" if precision == "fp32" else
                 f" (fp32-equivalent), {rate / floor:.2f} of the float32 floor"))
    s = random_dot_scene(args.size, seed=3, depth=3.0)
    ok = ~s.occluded
    print(f"end to end, {args.size}x{args.size} random-dot pair, range {args.disp_min}..{args.disp_max} "
          "(features of both views and both matching directions):")
    for model, precision in (("ncc", "fp32"), (args.model, "fp32"), (args.model, "int8")):
        cfg = MatchConfig(model=model, precision=precision)
        t = time.perf_counter()
        r = match(s.left, s.right, args.disp_min, args.disp_max, config=cfg)
        total = time.perf_counter() - t
        d1 = 100.0 * float((np.abs(r.disparity - s.disparity)[ok] > 1).mean())
        stages = {k: v / mp for k, v in r.timings.items() if v > 0.005}
        label = model if model == "ncc" else f"{model} {precision}"
        print(f"  {label:<12} {total / mp:6.2f} s/MP  D1 {d1:5.2f}%  per stage s/MP: "
              + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))


if __name__ == "__main__":
    main()
