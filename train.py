"""mope's entry point: ``python train.py [stage=...] [group=option ...] [key=value ...]``.

The stage (``cfg.stage``) picks what runs; see ``mope/run.py``. Hydra writes each run's
outputs to ``runs/...``.
"""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig):
    from mope.run import run

    return run(cfg)


if __name__ == "__main__":
    main()
