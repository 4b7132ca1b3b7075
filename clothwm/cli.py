"""``clothwm`` command line: ``clothwm quickstart`` runs the whole pipeline (see clothwm/quickstart.py)."""

from __future__ import annotations

import argparse
import sys

from clothwm.hugepages import reexec_with_huge_pages


def main(argv=None) -> int:
    reexec_with_huge_pages(argv)
    p = argparse.ArgumentParser(prog="clothwm", description="cloth flattening with world models, physics in the loop")
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("quickstart", help="tiny dataset -> RSSM + TSSM -> offline tables -> live eval, videos")
    q.add_argument("--config", default="configs/quickstart/cpu.yaml",
                   help="configs/quickstart/{cpu,smoke,gpu}.yaml (default: cpu, minutes on a laptop)")
    q.add_argument("--out", default="runs/quickstart", help="output directory; a rerun reuses what is there")
    q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    args = p.parse_args(argv)

    from clothwm.config import ConfigError
    from clothwm.quickstart import load_config, run
    from planners.mpc import PlannerError

    try:
        run(load_config(args.config, args.set), args.out)
    except (ConfigError, PlannerError, FileNotFoundError, ValueError) as e:
        print(f"clothwm {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
