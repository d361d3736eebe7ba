"""``python -m heartpatch.study --worker JOB_JSON``: the process of one variant (started by the study runner)."""

import sys

from heartpatch.study.worker import worker_main

if len(sys.argv) == 3 and sys.argv[1] == "--worker":
    sys.exit(worker_main(sys.argv[2]))
sys.exit("usage: python -m heartpatch.study --worker JOB_JSON (started by `heartpatch study`)")
