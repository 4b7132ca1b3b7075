"""``worldmodel`` command line: info, train, eval.

Errors a user can cause (bad config, missing data or checkpoint) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys

from clothwm.hugepages import reexec_with_huge_pages


def _info(args):
    from worldmodel.config import load_config
    from worldmodel.models import abstract_model, format_table, param_table

    cfg = load_config(args.config, args.set)
    print(f"{args.config}: {cfg.model.kind}, inputs {list(cfg.model.image.inputs)} -> "
          f"outputs {list(cfg.model.image.outputs)}, {cfg.model.image.size}px")
    print(format_table(param_table(abstract_model(cfg.model))))


def _train(args):
    from worldmodel import parallel

    parallel.init_distributed(args.coordinator, args.num_processes, args.process_id)
    from worldmodel.config import load_config
    from worldmodel.data import LazySteps
    from worldmodel.train import train

    cfg = load_config(args.config, args.set)
    episodes = LazySteps(args.data, cfg.data.split, cfg.model.image)  # train() loads it whole if data.stream says so
    train(cfg, episodes, args.out, steps=args.steps, progress=not args.quiet)


def _eval(args):
    from worldmodel.evaluate import evaluate_runs

    evaluate_runs(args.checkpoint, args.data, args.out, split=args.split, episodes=args.episodes,
                  names=args.names)


def main(argv=None) -> int:
    reexec_with_huge_pages(argv)
    p = argparse.ArgumentParser(prog="worldmodel", description="RSSM / TSSM world models for cloth")
    sub = p.add_subparsers(dest="cmd", required=True)

    q = sub.add_parser("info", help="print the per-module parameter table of a config")
    q.add_argument("--config", required=True)
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    q.set_defaults(fn=_info)

    q = sub.add_parser("train", help="train (or resume) a run")
    q.add_argument("--config", required=True)
    q.add_argument("--data", required=True, help="datagen dataset directory")
    q.add_argument("--out", required=True, help="run directory (resumed if it holds checkpoints)")
    q.add_argument("--steps", type=int, default=None, help="total updates (default: train.steps)")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q.add_argument("--coordinator", default=None, help="multi-host: coordinator HOST:PORT")
    q.add_argument("--num-processes", type=int, default=None, help="multi-host: number of processes")
    q.add_argument("--process-id", type=int, default=None, help="multi-host: this process's index")
    q.set_defaults(fn=_train)

    q = sub.add_parser("eval", help="Tables 5.3/5.4, rollout figure and training curves")
    q.add_argument("--checkpoint", nargs="+", required=True, help="run directories (or step directories)")
    q.add_argument("--data", required=True)
    q.add_argument("--out", required=True)
    q.add_argument("--split", default="eval", help="train | val | eval | all")
    q.add_argument("--episodes", type=int, default=None, help="use only the first N episodes of the split")
    q.add_argument("--names", nargs="+", default=None, help="row names (default: run directory names)")
    q.set_defaults(fn=_eval)

    args = p.parse_args(argv)
    from clothwm.config import ConfigError
    from worldmodel.checkpoint import CheckpointError
    from worldmodel.data import DataError
    from worldmodel.train import TrainingError

    errors: tuple[type[BaseException], ...] = (ConfigError, CheckpointError, DataError, TrainingError,
                                               FileNotFoundError)
    try:
        from datagen.store import DatasetError
        errors = errors + (DatasetError,)
    except ImportError:
        pass
    try:
        args.fn(args)
    except errors as e:
        print(f"worldmodel {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
