"""The closed-loop suites behind ``python -m bevcar.suite``: episodes, their cells, the executors
(in process and Ray), the run folder and the summary.

Why a package apart from the job: benchmarks, tests and plug-ins run episodes and suites through
these modules without importing a job, and Ray workers import them by name.
"""
