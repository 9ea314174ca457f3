"""The main job (the whole system): the stages in order on a cohort
(:mod:`~fowljax.run.pipeline`), content-keyed results that a re-run reuses
(:mod:`~fowljax.run.store`), progress lines (:mod:`~fowljax.run.progress`) and the HTML
report (:mod:`~fowljax.run.report`). The names below are imported on first use."""

from .._lazy import lazy_exports

_EXPORTS = {"run": ".pipeline", "CohortInput": ".pipeline", "RunSummary": ".pipeline",
            "STAGES": ".pipeline", "StageError": ".pipeline", "Store": ".store",
            "Progress": ".progress", "write_report": ".report"}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
