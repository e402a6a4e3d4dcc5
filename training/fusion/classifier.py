"""The fusion classifier: a small MLP trained on the collected cells (a fixed step budget or a
time budget), its ONNX export and its winner-take-all check."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from service.inference import card as card_schema
from service.inference import registry
from service.pipeline.matching_cost.fusion.cost import FusedCost
from service.pipeline.matching_cost.fusion.spec import FusionSpec
from training.data.sample import StereoSample
from training.fusion.samples import level_bands, level_inputs

#: learning-rate schedules of ``train_classifier``
SCHEDULES = ("step", "cosine")


def check_schedule(schedule: str) -> str:
    """``schedule`` if it is one of ``SCHEDULES``; ValueError otherwise."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be {' or '.join(SCHEDULES)}, not {schedule!r}")
    return schedule


def check_members(members: int) -> int:
    """``members`` if it is 1 or more; ValueError otherwise."""
    if members < 1:
        raise ValueError(f"members must be 1 or more, not {members}")
    return members


def check_steps(steps: int | None) -> int | None:
    """``steps`` if it is None (a time budget) or positive; ValueError otherwise."""
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be positive, not {steps}")
    return steps


def train_classifier(
    x: np.ndarray,
    y: np.ndarray,
    hidden: int = 32,
    minutes: float = 4.0,
    seed: int = 0,
    schedule: str = "step",
    log=print,
    steps: int | None = None,
    members: int = 1,
):
    """A two-hidden-layer MLP (ReLU) trained with BCE on soft targets, inputs standardised
    inside the model. Returns the torch module (eval mode).

    The budget is ``minutes`` of wall time, or with ``steps`` that many optimiser steps (the
    same classifier whatever the machine's speed), per member. ``schedule``: ``step`` (Adam at
    3e-3 for one epoch, then 1e-3 until the budget is spent: the final iterate keeps Adam's
    noise) or ``cosine`` (3e-3 decayed to 0 over the budget, by elapsed time or steps, so the run
    ends on a settled iterate). ``members`` > 1 trains that many MLPs on the same cells (seeds
    ``seed``, ``seed + 1``, ...: their initialisation and batch order differ) and returns their
    average as one MLP of ``members * hidden`` units a layer (the first layers stacked, the second
    block-diagonal, the output weights divided by ``members``): its logit is exactly the mean of
    the members' logits."""
    check_schedule(schedule)
    check_steps(steps)
    check_members(members)
    import torch

    f = x.shape[1]
    mean = torch.tensor(x.mean(axis=0))
    std = torch.tensor(x.std(axis=0) + 1e-4)

    class Fusion(torch.nn.Module):
        """Reads (F, N), one input per row (the layout ``fusion_inputs`` writes), so that the
        graph runs column-major matrix products without a transpose."""

        def __init__(self, width: int) -> None:
            super().__init__()
            self.register_buffer("mean", mean[:, None])
            self.register_buffer("std", std[:, None])
            self.l1 = torch.nn.Linear(f, width)
            self.l2 = torch.nn.Linear(width, width)
            self.l3 = torch.nn.Linear(width, 1)
            #: optimiser steps taken (recorded in the card; summed over the members)
            self.steps = 0

        def forward(self, inputs):
            z = (inputs - self.mean) / self.std
            z = torch.relu(self.l1.weight @ z + self.l1.bias[:, None])
            z = torch.relu(self.l2.weight @ z + self.l2.bias[:, None])
            return (self.l3.weight @ z + self.l3.bias[:, None])[0]

    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    batch = min(16384, xt.shape[0])

    def train_one(member_seed: int, tag: str) -> Fusion:
        torch.manual_seed(member_seed)
        model = Fusion(hidden)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        t0 = time.perf_counter()
        step = 0
        deadline = t0 + 60 * minutes

        def spent() -> float:
            """The share of the budget spent."""
            if steps is not None:
                return step / steps
            return (time.perf_counter() - t0) / (deadline - t0)

        total_steps = None
        while spent() < 1.0:
            perm = torch.randperm(xt.shape[0])
            for s in range(0, xt.shape[0] - batch + 1, batch):
                if schedule == "cosine":
                    done = min(1.0, spent())
                    for g in opt.param_groups:
                        g["lr"] = 3e-3 * 0.5 * (1.0 + np.cos(np.pi * done))
                idx = perm[s : s + batch]
                loss = loss_fn(model(xt[idx].T), yt[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                step += 1
                if step % 500 == 0:
                    log(f"{tag}step {step} loss {loss.item():.4f} ({time.perf_counter() - t0:.0f} s)")
                if spent() >= 1.0:
                    break
            if total_steps is None and schedule == "step":  # after the first epoch, a lower rate
                total_steps = step
                for g in opt.param_groups:
                    g["lr"] = 1e-3
        model.eval()
        model.steps = step
        return model

    if members == 1:
        return train_one(seed, "")
    trained = [train_one(seed + k, f"member {k + 1}/{members}: ") for k in range(members)]
    merged = Fusion(members * hidden)
    with torch.no_grad():
        merged.l1.weight.copy_(torch.cat([m.l1.weight for m in trained]))
        merged.l1.bias.copy_(torch.cat([m.l1.bias for m in trained]))
        merged.l2.weight.copy_(torch.block_diag(*[m.l2.weight for m in trained]))
        merged.l2.bias.copy_(torch.cat([m.l2.bias for m in trained]))
        merged.l3.weight.copy_(torch.cat([m.l3.weight for m in trained], dim=1) / members)
        merged.l3.bias.copy_(torch.stack([m.l3.bias for m in trained]).mean(dim=0))
    merged.eval()
    merged.steps = sum(m.steps for m in trained)
    return merged


def export_classifier(model, path: Path, inputs: int) -> None:
    import torch

    dummy = torch.zeros(inputs, 4)
    torch.onnx.export(
        model,
        (dummy,),
        str(path),
        input_names=["inputs"],
        output_names=["logits"],
        dynamic_axes={"inputs": {1: "cells"}, "logits": {0: "cells"}},
        opset_version=17,
        dynamo=False,
    )


def evaluate_wta(
    card: registry.ModelCard, model, spec: FusionSpec, scenes: list[StereoSample], rng: np.random.Generator
) -> dict:
    """Winner-take-all bad-1 (% of non-occluded known pixels) of the fusion on ``scenes`` at
    level 0 with propagated bands, and of the best single input (the per-pixel value of fusing)."""
    import torch

    bad = np.zeros(spec.costs + 1)
    total = 0
    for s in scenes:
        truth = s.disparity
        dmin = int(np.floor(np.nanmin(truth))) - 2
        dmax = int(np.ceil(np.nanmax(truth))) + 2
        lo, hi = level_bands(truth, dmin, dmax, rng, full=False)
        ones = np.ones(s.shape, bool)
        cost = FusedCost(card, spec=spec, classifier=False)
        x, valid = level_inputs(cost, s.left, s.right, ones, ones, lo, hi)
        with torch.no_grad():
            logit = model(torch.from_numpy(np.ascontiguousarray(x.T))).numpy()
        ok = np.isfinite(truth) & ~s.occluded
        volumes = []
        for j in range(spec.costs):
            v = np.full(valid.shape, np.inf, np.float32)
            v[valid] = x[:, 3 * j]
            volumes.append(v)
        fused = np.full(valid.shape, np.inf, np.float32)
        fused[valid] = -logit
        for j, v in enumerate([*volumes, fused]):
            d = lo + np.argmin(v, axis=2)
            bad[j] += float((np.abs(d - truth) > 1)[ok].sum())
        total += int(ok.sum())
    names = card_schema.fusion_experts(spec.as_card()) + ["fused"]
    return {n: round(100 * float(b) / max(1, total), 2) for n, b in zip(names, bad)}
