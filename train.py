"""mope's entry point: ``python train.py [stage=...] [group=option ...] [key=value ...]``.

The stage (``cfg.stage``) picks what runs; see ``mope/run.py``. Hydra writes each run's
outputs to ``runs/...``.
"""

import sys

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig):
    from mope.config import ConfigError
    from mope.run import run

    try:
        return run(cfg)
    except ConfigError as err:  # a wrong value: say which and what to do, no traceback
        print(f"mope: {err}", file=sys.stderr)
        sys.exit(2)


#: Hydra's flags that take no value; they may come anywhere on the command line.
_BARE_FLAGS = ("-m", "--multirun")


def flags_first(argv: list[str]) -> list[str]:
    """``argv`` with Hydra's value-less flags moved before the overrides.

    Hydra parses its command line with argparse, which refuses overrides after a flag
    (``python train.py +experiment=x -m seed=0,1,2`` fails with "unrecognized arguments");
    moving ``-m`` to the front lets the flag go anywhere.
    """
    head, rest = argv[:1], argv[1:]
    return head + [a for a in rest if a in _BARE_FLAGS] + [a for a in rest if a not in _BARE_FLAGS]


if __name__ == "__main__":
    sys.argv = flags_first(sys.argv)
    main()
