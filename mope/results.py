"""The results record every stream loop writes and :mod:`mope.report` reads.

One place names the record's format and file, so that the scenario-adaptation loop
(:mod:`mope.continual`), case generalization (:mod:`mope.case_generalization`) and the report agree.
"""

from __future__ import annotations

#: The ``format`` field of every ``results.json`` a stream loop writes.
FORMAT = "mope-continual-v1"
#: The file name of the record inside a run folder (``continual.out_dir``).
RESULTS_FILE = "results.json"
