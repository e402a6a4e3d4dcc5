"""The ``deepsim`` command line."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from service import __version__
from service.client.manifest import COLUMNS
from service.core.failures import FailureKind, describe
from service.core.request import FILE_FIELDS, MatchParams, MatchRequest, cli_flag
from service.errors import InputError
from service.pipeline.config import MatchConfig


def build_parser() -> argparse.ArgumentParser:
    """The `deepsim` command line (its subcommands and options), without running anything."""
    p = argparse.ArgumentParser(prog="deepsim", description="DeepSim stereo matching")
    p.add_argument("--version", action="version", version=f"deepsim {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser(
        "match",
        help="match an epipolar pair",
        description="Match LEFT against RIGHT. Disparity d: left (x, y) matches right (x - d, y).",
    )
    m.add_argument("left")
    m.add_argument("right")
    m.add_argument("--out", help="output folder (created); required unless --estimate")
    for name, info in MatchParams.model_fields.items():  # the request schema's fields, as options
        m.add_argument(cli_flag(name), dest=name, metavar=name.upper(), help=info.description)
    m.add_argument("--left-mask", help="left validity mask, non-zero = valid")
    m.add_argument("--right-mask", help="right validity mask, non-zero = valid")
    m.add_argument(
        "--estimate",
        action="store_true",
        help="print the pre-flight estimate as one JSON object (peak_memory_mb, seconds, levels) on "
        "stdout and exit without matching (reads the image headers only)",
    )
    m.add_argument("--memory-mb", type=float, help="memory budget per row strip, MiB")
    m.add_argument(
        "--cache-disk-mb",
        type=float,
        help="temporary disk a level cut into strips may fill with its costs, so that they are "
        "computed once (MiB, default 8192; 0: compute them twice)",
    )
    m.add_argument(
        "--kernels",
        choices=("numpy", "numba"),
        help="hot loops: numpy (the reference) or numba (compiled, the same maps); default "
        "DEEPSIM_KERNELS, else numba where it runs",
    )
    m.add_argument("--no-preview", action="store_true", help="do not draw preview.png")
    m.add_argument("--quiet", action="store_true", help="no progress on stderr")
    m.add_argument("--debug", action="store_true", help="show tracebacks")
    s = sub.add_parser(
        "serve",
        help="start the HTTP service",
        description="Start the HTTP service. Every setting also reads DEEPSIM_<NAME> (see docs/service.md).",
    )
    s.add_argument("--host", help="interface to listen on (DEEPSIM_HOST, default 127.0.0.1)")
    s.add_argument("--port", type=int, help="TCP port (DEEPSIM_PORT, default 8000)")
    s.add_argument("--data-dir", help="job store and results (DEEPSIM_DATA_DIR)")
    s.add_argument("--workers", type=int, help="worker processes (DEEPSIM_WORKERS)")
    w = sub.add_parser(
        "worker",
        help="run a Celery worker (DEEPSIM_BACKEND=celery scale-out)",
        description="Run a Celery worker taking jobs from DEEPSIM_REDIS_URL. Same settings as the API; the data "
        "directory must be the same shared storage, mounted at the same path.",
    )
    w.add_argument("--workers", type=int, help="worker processes (DEEPSIM_WORKERS)")
    w.add_argument("--name", help="Celery node name (default deepsim-<pid>@<host>)")
    sub.add_parser(
        "warmup",
        help="compile the numba kernels into their disk cache",
        description="Compile the numba kernels (or load them from NUMBA_CACHE_DIR / DEEPSIM_KERNEL_CACHE_DIR), "
        "so that no match pays a compilation. The Docker image runs it at build.",
    )
    b = sub.add_parser(
        "batch",
        help="send the pairs of a manifest to a service",
        description="Send every row of MANIFEST (CSV or JSON Lines: id, left, right, optional "
        + ", ".join(c for c in COLUMNS if c not in ("id", "left", "right"))
        + "; paths relative to the manifest; the match fields as for deepsim match) to a DeepSim "
        "service and download the results. A rerun skips finished rows and resumes submitted ones.",
    )
    b.add_argument("manifest")
    b.add_argument("--url", required=True, help="service address, e.g. http://127.0.0.1:8000")
    b.add_argument("--out", required=True, help="output folder (one sub-folder per row, and the ledger)")
    b.add_argument("--concurrency", type=int, default=4, help="rows in flight at once (default 4)")
    b.add_argument("--api-key", default=os.environ.get("DEEPSIM_API_KEY"), help="X-API-Key (or DEEPSIM_API_KEY)")
    b.add_argument("--force", action="store_true", help="redo every row, finished ones too")
    b.add_argument(
        "--server-root",
        help="send paths relative to this folder (the server's DEEPSIM_INPUT_ROOT, "
        "shared storage) instead of uploading the files",
    )
    b.add_argument("--json", action="store_true", help="JSON lines on stdout instead of progress")
    ls = sub.add_parser(
        "models",
        help="list the installed models and check their files",
        description="List the models (DEEPSIM_MODELS_DIR, else the installed deepsim_models package) with "
        "each graph's SHA-256, recomputed and checked against the model card. Exit status 1 if any fails.",
    )
    ls.add_argument("--json", action="store_true", help="the report as JSON on stdout")
    return p


def _models(args) -> int:
    import json

    from rich.console import Console

    from service.inference import registry

    try:
        rep = registry.report()
    except InputError as exc:
        print(f"deepsim: error: {exc}", file=sys.stderr)
        return 2
    ok = all(m["ok"] for m in rep["models"])
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0 if ok else 1
    console = Console(highlight=False)
    console.print(f"models in {rep['folder']}; default model: [bold]{rep['default']}[/bold]")
    for m in rep["models"]:
        mark = " (default)" if m["default"] else ""
        arch = f" ({m['architecture']})" if m["architecture"] != m["name"] else ""
        console.print(
            f"\n[bold]{m['name']}[/bold]{arch}{mark}: similarities {', '.join(m['similarities'])}; "
            f"precisions {', '.join(m['precisions'])}"
        )
        for sim, runs in m["runs"].items():
            networks = ", ".join(runs["networks"]) or "no network"
            console.print(f"  {sim}: costs {', '.join(runs['costs'])}; runs {networks}")
        for sim, model in m["moved"].items():
            console.print(f"  {sim}: moved to model {model} (the old spelling still runs it, with a warning)")
        for f in m["files"]:
            status = "[green]ok[/green]" if f["ok"] else f"[red]FAILED: {f['problem']}[/red]"
            n = f["bytes"]
            size = "missing" if n is None else f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"
            console.print(f"  {status}  {f['file']:<24} {size:>9}  sha256 {f['sha256']}", soft_wrap=True)
    if not rep["models"]:
        console.print("no model cards in that folder: only --model ncc is available")
    return 0 if ok else 1


def _batch(args) -> int:
    from pathlib import Path

    from service.client import manifest, report
    from service.client.batch import BatchRunner, Options

    if args.concurrency < 1:
        print("deepsim: error: --concurrency must be at least 1", file=sys.stderr)
        return 2
    try:
        rows = manifest.load(args.manifest)
    except manifest.ManifestError as exc:
        print(f"deepsim: error: {exc}", file=sys.stderr)
        return 2
    opts = Options(
        url=args.url,
        out=Path(args.out),
        concurrency=args.concurrency,
        api_key=args.api_key,
        force=args.force,
        server_root=Path(args.server_root) if args.server_root else None,
    )
    runner = BatchRunner(opts, report.choose(args.json))
    try:
        summary = runner.run(rows)
    finally:
        runner.close()
    return 1 if summary.failed else 0


def _service_settings(**overrides):
    """Settings from DEEPSIM_* and the options given, with the shipped models checked against
    their cards' SHA-256; None (after a one-line error) when either is wrong."""
    from pydantic import ValidationError

    from service.core.settings import Settings
    from service.inference import registry

    try:
        settings = Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        for err in exc.errors():
            print(f"deepsim: error: DEEPSIM_{'_'.join(map(str, err['loc'])).upper()}: {err['msg']}", file=sys.stderr)
        return None
    if settings.models_dir is not None:
        os.environ["DEEPSIM_MODELS_DIR"] = str(settings.models_dir)
    try:
        for card in registry.discover().values():
            registry.verify(card)
    except InputError as exc:
        print(f"deepsim: error: {exc}", file=sys.stderr)
        return None
    return settings


def _worker(args) -> int:
    from service.core.settings import get_settings

    if args.workers is not None:
        os.environ["DEEPSIM_WORKERS"] = str(args.workers)  # the Celery app reads the environment too
    settings = _service_settings()
    if settings is None:
        return 2
    get_settings.cache_clear()
    from service.jobs.worker import limit_threads

    limit_threads(settings.threads_per_worker)  # inherited by the Celery pool's forked children
    from service.jobs.celery_app import QUEUE, get_app

    app = get_app()

    name = args.name or f"deepsim-{os.getpid()}@%h"
    app.worker_main(
        [
            "worker",
            f"--concurrency={settings.workers}",
            "--pool=prefork",
            f"--queues={QUEUE}",
            f"--hostname={name}",
            f"--loglevel={settings.log_level}",
            "--without-gossip",
            "--without-mingle",
        ]
    )
    return 0


def _serve(args) -> int:
    import uvicorn

    from service.api.app import create_app

    settings = _service_settings(host=args.host, port=args.port, data_dir=args.data_dir, workers=args.workers)
    if settings is None:
        return 2
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        timeout_graceful_shutdown=int(settings.shutdown_grace_s) + 5,
        timeout_keep_alive=int(settings.keep_alive_s),
        limit_concurrency=settings.max_connections,
        h11_max_incomplete_event_size=settings.max_header_bytes,
    )
    return 0


@contextmanager
def _progress_bar(quiet: bool) -> Iterator[Callable[[float, str], None] | None]:
    """A rich progress bar on stderr for the match's progress callback (None when quiet or
    when stderr is not a terminal)."""
    if quiet or not sys.stderr.isatty():
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description:<30}"), BarColumn(), TaskProgressColumn(), TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True)) as bar:
        task = bar.add_task("reading", total=1.0)

        def show(fraction: float, stage: str) -> None:
            bar.update(task, completed=fraction, description=stage)

        yield show


def _warmup() -> int:
    """Compile the numba kernels into their disk cache (or load them from it), so that no
    match pays a compilation; prints the seconds per penalty form as JSON."""
    import json

    from service.pipeline.kernels import expected, numba_status, warmup

    if expected() == "numpy":
        print(json.dumps({"kernels": "numpy", "seconds": {}}))
        return 0
    why = numba_status()
    if why is not None:
        print(f"deepsim: the NumPy kernels will run: {why}", file=sys.stderr)
        return 1
    print(json.dumps({"kernels": "numba", "seconds": warmup()}))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "serve":
        return _serve(args)
    if args.command == "batch":
        return _batch(args)
    if args.command == "worker":
        return _worker(args)
    if args.command == "models":
        return _models(args)
    if args.command == "warmup":
        return _warmup()
    if not args.out and not args.estimate:
        print("deepsim: error: --out is required (or --estimate)", file=sys.stderr)
        return 2
    try:
        fields = {name: getattr(args, name) for name in MatchParams.model_fields}
        req = MatchRequest.parse(
            dict(
                fields,
                left=args.left,
                right=args.right,
                out_dir=args.out or "",
                left_mask=args.left_mask,
                right_mask=args.right_mask,
                preview=not args.no_preview,
            ),
            label=cli_flag,
        )
        budgets = {"memory_budget_mb": args.memory_mb, "cost_cache_mb": args.cache_disk_mb, "kernels": args.kernels}
        base = MatchConfig(**{k: v for k, v in budgets.items() if v is not None})
        from service.plan import plan_files

        plan = plan_files(req, {f: getattr(req, f) for f in FILE_FIELDS}, base=base, label=cli_flag)
        if plan.deprecated:
            print(f"deepsim: warning: {plan.deprecated}", file=sys.stderr)
        for name, why in plan.ignored.items():
            print(f"deepsim: warning: {cli_flag(name)} is ignored: {why}", file=sys.stderr)
        if args.estimate:
            import json

            print(json.dumps(plan.estimate))
            return 0
        from service.run import run_match

        with _progress_bar(args.quiet) as show:
            meta = run_match(req, base, show, label=cli_flag, plan=plan)
        if not args.quiet:
            t = meta["timings_s"]["total"]
            print(f"wrote {args.out} ({meta['inputs']['size']['width']}x{meta['inputs']['size']['height']}, {t:.2f} s)")
        return 0
    except Exception as exc:
        failure = describe(exc)
        if failure.kind == FailureKind.INTERNAL:  # a fault of ours: one line unless --debug
            if args.debug:
                raise
            print(f"deepsim: {failure.message} (rerun with --debug)", file=sys.stderr)
        else:
            print(f"deepsim: error: {failure.message}", file=sys.stderr)
        return failure.exit_code


if __name__ == "__main__":
    sys.exit(main())
