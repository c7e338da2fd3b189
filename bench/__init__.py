"""LLGD's benchmark suite: ``python -m bench`` (``make bench``) runs every table, writes
their JSON to ``bench/results/`` and the Markdown to ``docs/benchmarks.md``. Not part of
the tests: it prints figures and asserts nothing."""
