"""Benchmarks: ``gen3jax bench dynamics|cycle|scale`` (see :mod:`gen3jax.bench.cli` for the hook),
with the helpers they share: :mod:`~gen3jax.bench.timing` (latency, throughput) and
:mod:`~gen3jax.bench.hlo` (top-level XLA op counts)."""
