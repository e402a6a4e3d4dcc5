"""Grid search of SGM penalties for one of our models on the Middlebury training scenes (never
cones, which is held out) and on the generated validation set of ``benchmarks.calibrate_occlusion``
(never the held-out aerial set): the score is the mean of the two sets' D1, so that the choice
does not fit three Middlebury pairs alone. The grid is over P1, the P2 scale and, with
``--form adaptive`` (the default), the adaptive P2's edge shape (``Penalties.edge_adaptive``:
``beta``, ``floor``; their defaults are the NCC shape), or with ``--form edges`` MC-CNN's
two-image form (``Penalties.two_image_edges``: ``tau``, ``q1``, ``q2``, ``vertical``).
Run: ``python -m benchmarks.tune_penalties --model msaff [--similarity mlp] [--write-card]``;
``--write-card`` records the best in the model's card
(``sgm``), where the matcher takes the learned levels' penalties from unless a request sets its own."""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import itertools

from benchmarks.calibrate_occlusion import scores
from benchmarks.eval_middlebury import evaluate, parse_spec
from service.inference import card as card_schema
from service.inference import registry
from service.pipeline.sgm import Penalties
from training.data.validation import validation_set


def write_card(
    model: str, similarity: str, best: Penalties, score: dict, scenes: list[str], validation: bool, command: str
) -> None:
    path = card_schema.card_path(registry.models_dir(), model)
    card = card_schema.load(path)
    card.sgm[similarity] = card_schema.SgmEntry.model_validate(
        {
            "penalties": dataclasses.asdict(best),
            "tuned_on": scenes
            + (
                [
                    "generated validation set (benchmarks.calibrate_occlusion: aerial seed 777, "
                    "warped photographs seed 778)"
                ]
                if validation
                else []
            ),
            "D1_percent": score,
            "command": command,
            "date": _dt.date.today().isoformat(),
        }
    )
    card_schema.save(card, path)
    print(f"recorded in {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--model", default="msaff")
    ap.add_argument("--similarity", default="cosine", choices=["cosine", "mlp", "fused"])
    ap.add_argument(
        "--learned-levels",
        default="",
        help="learned levels while tuning, e.g. 0, or paper (0,1,2; default: the card's)",
    )
    ap.add_argument(
        "--scenes",
        nargs="*",
        default=["tsukuba", "venus", "teddy"],
        help="Middlebury training scenes in the score; none (--scenes with no name) scores the validation set alone",
    )
    ap.add_argument("--p1", nargs="*", type=float, default=[0.2, 0.4, 0.8, 1.0, 1.2])
    ap.add_argument("--p2", nargs="*", type=float, default=[1.0, 2.0, 3.0])
    ap.add_argument("--beta", nargs="*", type=float, default=[0.1], help="edge sharpness of the adaptive P2")
    ap.add_argument("--floor", nargs="*", type=float, default=[0.3], help="P2 across strong edges, as a share of P2")
    ap.add_argument("--form", choices=["adaptive", "edges"], default="adaptive", help="the penalties' form")
    ap.add_argument("--tau", nargs="*", type=float, default=[0.05], help="edges: grey step that counts as an edge")
    ap.add_argument("--q1", nargs="*", type=float, default=[2.0], help="edges: divisor where one image has an edge")
    ap.add_argument("--q2", nargs="*", type=float, default=[2.0], help="edges: further divisor where both have")
    ap.add_argument("--vertical", nargs="*", type=float, default=[1.0], help="edges: P1 divisor on vertical paths")
    ap.add_argument("--no-validation", action="store_true", help="score on the Middlebury scenes alone")
    ap.add_argument("--write-card", action="store_true", help="record the best penalties in the model's card")
    args = ap.parse_args()
    if "cones" in args.scenes:
        ap.error("cones is held out: tune on training scenes only")
    if not args.scenes and args.no_validation:
        ap.error("--scenes with no scene and --no-validation leave nothing to score")
    learned = args.model != "ncc"
    if args.write_card and not learned:
        ap.error("--write-card is for learned models (NCC's penalties live in MatchConfig)")
    samples = None if args.no_validation else validation_set()
    results = []
    if args.form == "edges":
        shapes = [
            ({"tau": t, "q1": a, "q2": b, "vertical": v}, f"tau {t:<5} q1 {a:<4} q2 {b:<4} vertical {v:<4}")
            for t, a, b, v in itertools.product(args.tau, args.q1, args.q2, args.vertical)
        ]
    else:
        shapes = [
            ({"beta": b, "floor": f}, f"beta {b:<5} floor {f:<5}") for b, f in itertools.product(args.beta, args.floor)
        ]
    for p1, p2, (shape, shape_text) in itertools.product(args.p1, args.p2, shapes):
        if p2 < p1:
            continue
        if args.form == "edges":
            pen = Penalties.two_image_edges(p1, p2, **shape)
        else:
            pen = Penalties.edge_adaptive(p1, p2, **shape)
        spec = args.model if not learned else f"{args.model}/{args.similarity}"
        if learned and args.learned_levels:
            spec += f":{args.learned_levels}"
        base = parse_spec(spec)
        cfg = dataclasses.replace(base, learned_penalties=pen) if learned else dataclasses.replace(base, penalties=pen)
        score = {}
        d1 = []
        if args.scenes:
            rows = evaluate(args.data, args.scenes, cfg, models=(spec,))
            d1 = [r[f"deepsim_{spec}"]["D1"] for r in rows]
            score["middlebury"] = round(sum(d1) / len(d1), 3)
        if samples is not None:
            score["validation"] = round(scores(samples, cfg)["d1"], 3)
        mean = sum(score.values()) / len(score)
        results.append((mean, pen, score))
        print(
            f"P1 {p1:<5} P2 {p2:<5} {shape_text}"
            + (f" Middlebury D1 {d1} mean {score['middlebury']:.2f}" if d1 else "")
            + (f"{',' if d1 else ''} validation D1 {score['validation']:.2f}" if samples is not None else "")
            + f"; score {mean:.2f}",
            flush=True,
        )
    best = min(results, key=lambda r: r[0])
    print(f"best: {best[1]} score {best[0]:.2f} ({best[2]})")
    if args.write_card:
        levels = f"--learned-levels {args.learned_levels} " if args.learned_levels else ""
        command = (
            f"python -m benchmarks.tune_penalties --model {args.model} --similarity {args.similarity} {levels}"
            "--scenes"
            + "".join(f" {name}" for name in args.scenes)
            + " "
            + ("--no-validation " if args.no_validation else "")
            + f"--p1 {' '.join(map(str, args.p1))} --p2 {' '.join(map(str, args.p2))} "
            + (
                f"--form edges --tau {' '.join(map(str, args.tau))} --q1 {' '.join(map(str, args.q1))} "
                f"--q2 {' '.join(map(str, args.q2))} --vertical {' '.join(map(str, args.vertical))} --write-card"
                if args.form == "edges"
                else f"--beta {' '.join(map(str, args.beta))} --floor {' '.join(map(str, args.floor))} --write-card"
            )
        )
        target = parse_spec(f"{args.model}/{args.similarity}")  # the model an old spelling runs
        write_card(target.model, target.similarity, best[1], best[2], args.scenes, samples is not None, command)


if __name__ == "__main__":
    main()
