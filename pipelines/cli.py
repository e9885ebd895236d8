"""Pipeline commands of the ``u2rle`` CLI: trial, sweep, ablate, report, mlflow-server.

    u2rle trial  --space search_spaces/debug.yaml [--set refine.loss.nu=3] [--tracking-uri URI]
    u2rle sweep  --space search_spaces/debug.yaml [--tracking-uri URI] [--storage DIR] [--address ADDR]
    u2rle sweep  --resume NAME [--storage DIR]
    u2rle ablate --space search_spaces/ablation.yaml [--seeds 0,1,2] [--out DIR]
    u2rle report --experiment NAME [--tracking-uri URI] --out DIR
    u2rle mlflow-server [--backend-store-uri sqlite:///runs/mlflow.db] [--port 5000]

Ray, Optuna and MLflow are imported only when a command runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

DEFAULT_STORAGE = Path("runs")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tracking-uri", help="MLflow tracking URI: sqlite:///PATH or http://HOST:PORT "
                   "(default: sqlite:///<storage>/mlflow.db)")
    p.add_argument("--experiment", help="MLflow experiment name (default: the space file's name)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a trial setting, e.g. --set refine.loss.nu=3 (repeatable)")


def _add_model_name(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model-name", help="registered model name (default: u2rle-<experiment>)")


def add_pipeline_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trial", help="run one trial in-process (no Ray), logged to MLflow",
                       description="Debug one trial locally: both stages, merge search, validation metrics. "
                                   "Breakpoints work; stages come from (and go to) the stage cache.")
    p.add_argument("--space", type=Path, required=True)
    _add_common(p)
    p.add_argument("--storage", type=Path, default=DEFAULT_STORAGE, help="where trials and the stage cache live")
    p.add_argument("--name", help="trial folder name (default: <space>-trial-<time>)")
    p.add_argument("--point", choices=["fixed", "paper"], default="paper",
                   help="sampled keys at the space's paper starting point, or only the fixed settings")
    p.add_argument("--no-cache", action="store_true", help="train both stages afresh in the trial folder")
    p.add_argument("--progress", action="store_true", help="show training progress bars")
    p.add_argument("--register", action="store_true", help="also log the trial as an MLflow model and register it")
    _add_model_name(p)
    p.set_defaults(func=_cmd_trial)

    p = sub.add_parser("sweep", help="hyper-parameter sweep on Ray Tune + Optuna, tracked in MLflow",
                       description="Launch (or resume) a sweep of trials on Ray Tune.")
    p.add_argument("--space", type=Path, help="search space YAML (not needed with --resume)")
    _add_common(p)
    p.add_argument("--storage", default=str(DEFAULT_STORAGE / "sweeps"),
                   help="sweep storage: a folder (shared by every node on a cluster) or s3://BUCKET/PREFIX "
                        "(credentials and endpoint from the AWS_* variables, AWS_ENDPOINT_URL)")
    p.add_argument("--stage-cache", metavar="DIR_OR_S3_URI",
                   help="a stage cache shared with other sweeps (default: <storage>/<name>/cache)")
    p.add_argument("--tracking-deadline", type=float, metavar="SECONDS",
                   help="stop cleanly (resumable) when the tracking server stays unreachable this long "
                        "(default 900; meanwhile what cannot be sent is queued and replayed)")
    p.add_argument("--name", help="sweep name (default: <space>-<time>)")
    p.add_argument("--address", help="connect to an existing Ray cluster (e.g. auto or HEAD:6379)")
    p.add_argument("--resume", metavar="NAME", help="continue the sweep NAME after its driver stopped")
    p.add_argument("--num-samples", type=int, help="override search.num_samples")
    p.add_argument("--num-cpus", type=int, help="CPUs for a local Ray instance")
    p.add_argument("--no-test", action="store_true", help="skip the best trial's test-split evaluation")
    p.add_argument("--trial-fn", metavar="MODULE:FUNCTION",
                   help="run this function instead of the real trial (e.g. pipelines.stub_trial:stub_trial, "
                        "known objective curves in seconds: a dry run of the sweep machinery)")
    p.add_argument("--no-register", action="store_true",
                   help="do not register the best trial as an MLflow model (alias champion)")
    _add_model_name(p)
    p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                   help="Ray Tune's own progress tables and the trials' logs (default: a compact table)")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("ablate", help="the paper's ablations over seeds, with report.md",
                       description="Run the ablation grid of a space file (its 'ablation' section) over seeds.")
    p.add_argument("--space", type=Path, default=Path("search_spaces/ablation.yaml"))
    _add_common(p)
    p.add_argument("--seeds", help="comma-separated seeds (default: the space's)")
    p.add_argument("--storage", type=Path, default=DEFAULT_STORAGE / "sweeps")
    p.add_argument("--name", help="ablation name (default: <space>-<time>)")
    p.add_argument("--out", type=Path, help="report folder (default: <storage>/<name>/report)")
    p.add_argument("--address", help="connect to an existing Ray cluster")
    p.add_argument("--num-cpus", type=int)
    p.add_argument("--register", action="store_true",
                   help="register each variant's best seed as a model version, aliased by the variant's name")
    _add_model_name(p)
    p.set_defaults(func=_cmd_ablate)

    p = sub.add_parser("report", help="a self-contained HTML/Markdown comparison of an experiment's runs",
                       description="Turn an MLflow experiment into a comparison page.")
    p.add_argument("--experiment", required=True)
    p.add_argument("--tracking-uri", help="default: sqlite:///runs/sweeps/mlflow.db")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("mlflow-server", help="start an MLflow tracking server on 127.0.0.1",
                       description="An MLflow tracking server for dashboards and cluster sweeps.")
    p.add_argument("--backend-store-uri", default=f"sqlite:///{(DEFAULT_STORAGE / 'sweeps' / 'mlflow.db')}")
    p.add_argument("--artifacts-destination", default=str(DEFAULT_STORAGE / "sweeps" / "mlartifacts"),
                   help="a folder or s3://BUCKET/PREFIX (the server uploads artifacts there with the AWS_* "
                        "variables)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; 0.0.0.0 exposes it)")
    p.add_argument("--port", type=int, default=5000)
    p.set_defaults(func=_cmd_mlflow_server)

    from pipelines.serve_options import add_serve_arguments

    p = sub.add_parser("serve", help="serve a registered model over HTTP on 127.0.0.1, with bounded requests",
                       description="MLflow's scoring server (/invocations, /ping, /health, /version) for a u2rle "
                                   "model, from this environment: request bodies and image sizes are bounded.")
    add_serve_arguments(p)
    p.set_defaults(func=_cmd_serve)


def _raise_interrupt_on_sigterm() -> None:
    """SIGTERM stops a command like Ctrl-C does (its cleanup runs, its runs end KILLED)."""
    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)


def _cmd_trial(args: argparse.Namespace) -> int:
    from pipelines.local import run_local_trial

    _raise_interrupt_on_sigterm()
    res = run_local_trial(args.space, overrides=args.overrides, tracking_uri=args.tracking_uri,
                          experiment=args.experiment, storage=args.storage, name=args.name,
                          point=args.point, use_cache=not args.no_cache, progress=args.progress,
                          register=args.register, model_name=args.model_name)
    m = res.metrics
    print(f"trial folder: {res.workdir}")
    if args.register:
        print(f"model: {json.loads((res.workdir / 'model.json').read_text())['uri']}")
    print(f"merge policy: {res.policy.to_dict()}")
    for row in ("initial", "refine", "merged"):
        r = res.rows[row]
        print(f"  {row:8s} depth_err_mean={r['depth_err_mean']:.4f}  iou2d={100 * r['iou2d']:.2f}%")
    print(f"objective ({res.policy.mode}): {m['objective']:.4f}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pipelines.sweep import run_sweep

    if not args.space and not args.resume:
        print("u2rle sweep: give --space FILE (or --resume NAME)", file=sys.stderr)
        return 2
    space = args.space
    if args.resume and not space:
        from pipelines.sweep import read_sweep_record

        saved = read_sweep_record(args.storage, args.resume)
        if saved is None:
            print(f"u2rle sweep: {args.storage}/{args.resume}/u2rle_sweep.json: no such sweep to resume",
                  file=sys.stderr)
            return 2
        space = Path(saved["space_path"])
    if args.tracking_deadline is not None:
        os.environ["U2RLE_TRACKING_DEADLINE_S"] = str(args.tracking_deadline)
    from pipelines.sweep import SweepInterrupted

    try:
        res = run_sweep(space, tracking_uri=args.tracking_uri, storage=args.storage, experiment=args.experiment,
                        name=args.name, address=args.address, resume=args.resume, overrides=args.overrides,
                        num_samples=args.num_samples, num_cpus=args.num_cpus, evaluate_test=not args.no_test,
                        stage_cache=args.stage_cache, trial_fn=args.trial_fn,
                        register_model=not args.no_register, model_name=args.model_name,
                        verbose=getattr(args, "verbose", 0))
    except SweepInterrupted as exc:
        print(f"u2rle sweep: {exc}", file=sys.stderr, flush=True)
        return exc.exit_code
    print(f"sweep {res.name}: {res.n_trials} trials ({res.n_errored} failed), "
          f"{res.stage_trainings} stage trainings, {res.wall_s:.0f} s")
    print(f"best trial: {res.best_trial_id}, policy {res.best_policy}")
    if res.best_metrics:  # the method in one line: merged vs initial vs refinement on validation
        from pipelines.progress import method_summary

        print(f"  {method_summary(res.best_metrics)}")
    if res.test_metrics:
        print(f"  test depth_err_mean {res.test_metrics.get('test/depth_err_mean')}, "
              f"test iou2d {res.test_metrics.get('test/iou2d')}")
    print(f"MLflow experiment {res.experiment!r}, parent run {res.parent_run_id}")
    if res.model_uri:
        print(f"model: {res.model_uri} (alias champion: {res.model_uri.rsplit('/', 1)[0]}@champion)")
    elif res.best_trial_id and not args.no_register:
        print("model: not registered (see the log and the parent run's tag u2rle.model_error)", file=sys.stderr)
    return 0


def _cmd_ablate(args: argparse.Namespace) -> int:
    from pipelines.ablation import run_ablation
    from pipelines.sweep import SweepInterrupted

    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else None
    try:
        res = run_ablation(args.space, seeds=seeds, tracking_uri=args.tracking_uri, storage=args.storage,
                           experiment=args.experiment, name=args.name, out=args.out, address=args.address,
                           overrides=args.overrides, num_cpus=args.num_cpus, register=args.register,
                           model_name=args.model_name)
    except SweepInterrupted as exc:
        print(f"u2rle ablate: {exc}", file=sys.stderr, flush=True)
        return exc.exit_code
    print(res.report_path.read_text())
    print(f"report: {res.report_path}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from pipelines.report import build_report
    from pipelines.tracking import default_tracking_uri

    uri = args.tracking_uri or default_tracking_uri(DEFAULT_STORAGE / "sweeps")
    html = build_report(args.experiment, uri, args.out)
    print(f"wrote {html} and {html.with_suffix('.md')}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from pipelines.served_model import serve

    return serve(args)


def _cmd_mlflow_server(args: argparse.Namespace) -> int:
    from pipelines.mlflow_server import MlflowServer

    def on_term(signum, frame):  # SIGTERM like Ctrl-C: leave the with-block, which stops the server
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        with MlflowServer(args.backend_store_uri, args.artifacts_destination, host=args.host,
                          port=args.port) as srv:
            print(f"MLflow tracking server at {srv.url} (pid {srv.proc.pid}; Ctrl-C or SIGTERM stops it)",
                  flush=True)
            try:
                while srv.alive():
                    time.sleep(1)
            except KeyboardInterrupt:
                print("stopping the MLflow tracking server", flush=True)
    except KeyboardInterrupt:  # a signal during startup: MlflowServer.start stopped what it started
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
    return 0
