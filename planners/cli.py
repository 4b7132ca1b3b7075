"""``planners`` command line: ``eval`` (live or ``--replay``), ``video`` and ``compare``.

Errors a user can cause (bad config, unknown agent, missing checkpoint or record) print one line and exit 2.
"""

from __future__ import annotations

import argparse
import sys

from clothwm.hugepages import reexec_with_huge_pages


def _eval(args):
    from planners.config import load_config

    cfg = load_config(args.config, args.set)
    if args.replay:
        from planners.replay import replay_evaluate

        replay_evaluate(cfg, args.agent, args.replay, args.out, split=args.split, episodes=args.episodes,
                        progress=not args.quiet)
    else:
        from planners.evaluate import evaluate

        evaluate(cfg, args.agent, args.out, progress=not args.quiet, videos=not args.no_video)


def _video(args):
    from planners.config import load_config
    from planners.video import render_videos

    cfg = load_config(args.config, args.set)
    files = render_videos(cfg, args.out, args.agent, episodes=args.episode or None, set_name=args.eval_set)
    print("wrote " + ", ".join(str(f) for f in files))


def _compare(args):
    from planners.compare import compare, markdown, write

    result = compare(args.runs, agents=args.agent or None, resamples=args.resamples, seed=args.seed)
    files = write(result, args.out)
    print(markdown(result))
    print("wrote " + ", ".join(str(f) for f in files))


def main(argv=None) -> int:
    reexec_with_huge_pages(argv)
    p = argparse.ArgumentParser(prog="planners", description="CEM-MPC agents and live closed-loop evaluation")
    sub = p.add_subparsers(dest="cmd", required=True)
    agent_help = "random | random_on_mask | oracle | NAME=RUN_DIR (RSSM/TSSM checkpoint); repeat for several"

    q = sub.add_parser("eval", help="evaluate agents live in the simulator on the config's fixed eval sets")
    q.add_argument("--config", required=True, help="configs/eval/<name>.yaml")
    q.add_argument("--agent", action="append", required=True, help=agent_help)
    q.add_argument("--out", required=True, help="output directory (records are reused on a rerun)")
    q.add_argument("--replay", default=None, metavar="DATASET",
                   help="the dissertation's protocol: act from each recorded state of a dataset stored with "
                        "particles, execute once, measure NC")
    q.add_argument("--split", default="eval", help="dataset split for --replay: train | val | eval | all")
    q.add_argument("--episodes", type=int, default=None, help="--replay: at most this many episodes")
    q.add_argument("--no-video", action="store_true", help="skip the mp4s")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(fn=_eval)

    q = sub.add_parser("video", help="render episodes of an earlier eval again from its records")
    q.add_argument("--config", required=True)
    q.add_argument("--out", required=True, help="the eval's output directory")
    q.add_argument("--agent", action="append", required=True, help="agent name(s) as in the eval")
    q.add_argument("--episode", type=int, action="append", default=[], help="episode index (repeatable)")
    q.add_argument("--eval-set", default=None, help="eval set name (default: the config's first)")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    q.set_defaults(fn=_video)

    q = sub.add_parser("compare", help="paired differences between agents across several evals of the same eval "
                                       "sets (e.g. models trained from different seeds), per run and pooled")
    q.add_argument("runs", nargs="+", metavar="EVAL_DIR", help="output folders of `planners eval`")
    q.add_argument("--out", required=True, help="where compare.json and compare.md go")
    q.add_argument("--agent", action="append", default=[], help="agent name(s) to compare, in this order "
                                                                "(default: all that every folder holds)")
    q.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples")
    q.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    q.set_defaults(fn=_compare)

    args = p.parse_args(argv)
    from clothwm.config import ConfigError
    from planners.mpc import PlannerError

    try:
        args.fn(args)
    except (ConfigError, PlannerError, FileNotFoundError, ValueError) as e:
        print(f"planners {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
