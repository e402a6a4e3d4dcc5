"""Grid search of SGM penalties for one of our models on the Middlebury training scenes (never
cones, which is held out) and on the generated validation set of ``benchmarks.calibrate_occlusion``
(never the held-out aerial set): the score is the mean of the two sets' D1, so that the choice
does not fit three Middlebury pairs alone. Run: ``python -m benchmarks.tune_penalties --model msaff
[--similarity mlp] [--write-card]``; ``--write-card`` records the best in the model's card
(``sgm``), where the matcher takes the learned levels' penalties from unless a request sets its own."""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import itertools
import json

from benchmarks.calibrate_occlusion import scores, validation_set
from benchmarks.eval_middlebury import evaluate
from service.inference import registry
from service.pipeline.matcher import MatchConfig
from service.pipeline.sgm import Penalties


def grid_penalties(p1: float, p2: float) -> Penalties:
    """Adaptive P2 scaled with p2: alpha / (|dI| + beta) + gamma with alpha 0.1 p2, gamma 0.3 p2."""
    return Penalties(p1=p1, p2=p2, adaptive=True, alpha=0.1 * p2, beta=0.1, gamma=0.3 * p2)


def write_card(model: str, similarity: str, best: Penalties, score: dict, scenes: list[str], command: str) -> None:
    path = registry.models_dir() / f"{model}.card.json"
    card = json.loads(path.read_text())
    card.setdefault("sgm", {})[similarity] = {
        "penalties": dataclasses.asdict(best),
        "tuned_on": scenes + ["generated validation set (benchmarks.calibrate_occlusion: aerial seed 777, "
                              "warped photographs seed 778)"],
        "D1_percent": score,
        "command": command,
        "date": _dt.date.today().isoformat(),
    }
    path.write_text(json.dumps(card, indent=2) + "\n")
    print(f"recorded in {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--model", default="msaff")
    ap.add_argument("--similarity", default="cosine", choices=["cosine", "mlp"])
    ap.add_argument("--scenes", nargs="*", default=["tsukuba", "venus", "teddy"])
    ap.add_argument("--p1", nargs="*", type=float, default=[0.2, 0.4, 0.8, 1.0, 1.2])
    ap.add_argument("--p2", nargs="*", type=float, default=[1.0, 2.0, 3.0])
    ap.add_argument("--no-validation", action="store_true", help="score on the Middlebury scenes alone")
    ap.add_argument("--write-card", action="store_true", help="record the best penalties in the model's card")
    args = ap.parse_args()
    if "cones" in args.scenes:
        ap.error("cones is held out: tune on training scenes only")
    learned = args.model != "ncc"
    key = "learned_penalties" if learned else "penalties"
    samples = None if args.no_validation else validation_set()
    results = []
    for p1, p2 in itertools.product(args.p1, args.p2):
        if p2 < p1:
            continue
        pen = grid_penalties(p1, p2)
        cfg = dataclasses.replace(MatchConfig(model=args.model, similarity=args.similarity), **{key: pen})
        rows = evaluate(args.data, args.scenes, cfg, models=(args.model,))
        d1 = [r[f"deepsim_{args.model}"]["D1"] for r in rows]
        score = {"middlebury": round(sum(d1) / len(d1), 3)}
        if samples is not None:
            score["validation"] = round(scores(samples, cfg)["d1"], 3)
        mean = sum(score.values()) / len(score)
        results.append((mean, p1, p2, score))
        print(f"P1 {p1:<5} P2 {p2:<5} Middlebury D1 {d1} mean {score['middlebury']:.2f}"
              + (f", validation D1 {score['validation']:.2f}" if samples is not None else "")
              + f"; score {mean:.2f}", flush=True)
    best = min(results)
    print(f"best: P1 {best[1]} P2 {best[2]} score {best[0]:.2f} ({best[3]})")
    if args.write_card:
        if not learned:
            ap.error("--write-card is for learned models (NCC's penalties live in MatchConfig)")
        command = (f"python -m benchmarks.tune_penalties --model {args.model} --similarity {args.similarity} "
                   f"--p1 {' '.join(map(str, args.p1))} --p2 {' '.join(map(str, args.p2))} --write-card")
        write_card(args.model, args.similarity, grid_penalties(best[1], best[2]), best[3], args.scenes, command)


if __name__ == "__main__":
    main()
