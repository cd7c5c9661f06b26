"""Benchmarks for voxcast.

Submodules (imported on demand, nothing heavy is loaded here):

* :mod:`voxcast.bench.common` – cold-cache control, timing, statistics, atomic JSON reports and
  the analytical model of Kim (2008) §3.2;
* :mod:`voxcast.bench.slicing` – the §3.3 slicing benchmark (``python -m voxcast.bench.slicing``).
"""

__all__: list[str] = []
