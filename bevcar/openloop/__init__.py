"""The open-loop robustness evaluation behind ``python -m bevcar.robustness``.

Why a package apart from the job: the job module holds only its command line and orchestration;
what it runs (the run folder, the evaluation loop, its ``--jobs`` shard processes, the summary
and its tables) lives here, where tests, benchmarks and other tools import it without importing
a job.
"""
