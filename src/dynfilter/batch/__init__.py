"""``dynfilter batch``: one run per recording as Ray tasks, from one laptop to a cluster (docs/batch.md).

- :mod:`.plan`: the recordings, their names, validated configs and declared resources;
- :mod:`.task`: one recording's run (fresh or resumed) as a record;
- :mod:`.gather`: the driver (lock, Ray, submission, retries, progress);
- :mod:`.report`: ``batch.json``, ``batch.csv``, the final table and ``batch.png``.

Ray is the ``cluster`` extra (``pip install "dynfilter[cluster]"``); nothing here imports it
until a batch runs.
"""

from .gather import BatchSettings, run_batch

__all__ = ["BatchSettings", "run_batch"]
