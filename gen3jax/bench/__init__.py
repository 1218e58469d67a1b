"""Benchmarks (``gen3jax bench NAME``, registered by :mod:`gen3jax.cli.bench`), with the helpers they
share: :mod:`~gen3jax.bench.timing` (latency, throughput, target tables) and :mod:`~gen3jax.bench.hlo`
(top-level XLA op counts)."""
