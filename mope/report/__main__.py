"""``python -m mope.report <folder> [--out DIR]`` (see :mod:`mope.report.cli`)."""

from mope.report.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
