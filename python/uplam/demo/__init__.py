"""``uplam demo``: the synthetic drive mapped, evaluated and localized, reported like the
paper (Tables II-VI, Fig. 1, 4, 5, 6). docs/evaluation.md describes the protocol.

Typical use::

    from uplam.config import UplamConfig
    from uplam.demo import demo_config, run_demo, write_outputs

    cfg = demo_config(UplamConfig(), quick=True, seed=0)
    result = run_demo(cfg)
    metrics, details = write_outputs(result, Path("out"), quick=True, command="python")
"""

from uplam.demo.pipeline import METHODS, DemoResult, demo_config, run_demo
from uplam.demo.report import build_metrics, print_tables, write_outputs
from uplam.demo.variants import VARIANTS

__all__ = [
    "METHODS",
    "VARIANTS",
    "DemoResult",
    "build_metrics",
    "demo_config",
    "print_tables",
    "run_demo",
    "write_outputs",
]
