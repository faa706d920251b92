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


if __name__ == "__main__":
    main()
