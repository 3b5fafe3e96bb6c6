"""Shared test settings.

Hypothesis's per-example deadline measures speed, and speed belongs to the benchmarks: on a
loaded machine a correct example can take longer than the default 200 ms, which would fail a
test for the machine's load, not for the code. The `skyflock` profile keeps every other
default and drops the deadline.
"""

from hypothesis import settings

settings.register_profile("skyflock", deadline=None)
settings.load_profile("skyflock")
