"""mope's entry point: ``python train.py [stage=...] [group=option ...] [key=value ...]``.

The stage (``cfg.stage``) picks what runs; see ``mope/run.py``. Hydra writes each run's
outputs to ``runs/...``.
"""

import sys

import hydra
from omegaconf import DictConfig


from mope.schema import register_schemas

register_schemas()  # the stage sections' schemas, as schema/<section> in Hydra's ConfigStore


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig):
    from mope.errors import MopeError
    from mope.run import run

    try:
        return run(cfg)
    except (MopeError, FileNotFoundError) as err:  # a wrong input: say which and what to do, no traceback
        print(f"mope: {one_line(err)}", file=sys.stderr)
        sys.exit(2)


def one_line(err: BaseException) -> str:
    """The error's message on one line (a missing file's message names the file)."""
    text = " ".join(str(err).split())
    if isinstance(err, FileNotFoundError) and err.filename and str(err.filename) not in text:
        text = f"{err.filename} does not exist ({text})"
    return text or type(err).__name__


#: Hydra's flags that take no value; they may come anywhere on the command line.
_BARE_FLAGS = ("-m", "--multirun")
#: ``group=null`` is not a valid Hydra override (it fails inside Hydra): the option that turns it off.
_NULL_GROUPS = {"logger=null": "logger=none"}


def flags_first(argv: list[str]) -> list[str]:
    """``argv`` with Hydra's value-less flags moved before the overrides.

    Hydra parses its command line with argparse, which refuses overrides after a flag
    (``python train.py +experiment=x -m seed=0,1,2`` fails with "unrecognized arguments");
    moving ``-m`` to the front lets the flag go anywhere. ``logger=null`` becomes ``logger=none``
    (Hydra refuses a null group choice; ``conf/logger/none.yaml`` turns logging off).
    """
    head, rest = argv[:1], [_NULL_GROUPS.get(a, a) for a in argv[1:]]
    return head + [a for a in rest if a in _BARE_FLAGS] + [a for a in rest if a not in _BARE_FLAGS]


if __name__ == "__main__":
    sys.argv = flags_first(sys.argv)
    main()
