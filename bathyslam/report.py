"""The run report as a typed value: what the CLI prints and the benchmarks tabulate, read
from `report.json` (or the dict `pipeline.run` returns) in one place, so no caller
digs through its string keys."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bathyslam.errors import BathyslamError
from bathyslam.evaluation.stats import LoopTruthSummary


@dataclass(frozen=True)
class BeforeAfter:
    """A metric of the dead-reckoned result and of the optimised one."""

    dr: float
    optimised: float

    @property
    def ratio(self) -> float:
        return self.optimised / self.dr if self.dr else float("nan")


@dataclass(frozen=True)
class StageTime:
    name: str
    status: str
    seconds: float


@dataclass(frozen=True)
class RunReport:
    """One run's report; fields are None where the run did not get that far or had no truth."""

    config: str
    stages: tuple[StageTime, ...]
    skipped_stages: tuple[str, ...]
    survey: dict[str, Any]  # `summary.survey_summary`, printed as it is
    pairs_scored: int | None = None
    loops_proposed: int | None = None
    verified: int | None = None
    accepted: int | None = None
    loop_factors: int | None = None
    loops_kept: int | None = None
    consistency_m: BeforeAfter | None = None
    no_loops_because: str | None = None
    # with ground truth
    max_drift_pct: float | None = None
    paper_ap: float | None = None
    position_free_ap: float | None = None
    candidate_ap: float | None = None
    ate_m: BeforeAfter | None = None
    rpe_m: BeforeAfter | None = None
    rpe_delta_m: float | None = None
    verified_truth: LoopTruthSummary | None = None
    kept_truth: LoopTruthSummary | None = None

    def seconds(self, stage: str) -> float | None:
        return next((s.seconds for s in self.stages if s.name == stage), None)

    @classmethod
    def from_dict(cls, report: dict[str, Any]) -> "RunReport":
        st, ev = report["stages"], report.get("evaluation", {})
        det, ver, graph = st.get("detection", {}), st.get("verification", {}), st.get("graph", {})
        mp, loops = st.get("mapping", {}), ev.get("loops", {})

        def both(a: dict, b: dict, key: str) -> BeforeAfter | None:
            return BeforeAfter(a[key], b[key]) if key in a and key in b else None

        def truth(entry: dict | None) -> LoopTruthSummary | None:
            return LoopTruthSummary(**entry) if entry else None

        return cls(
            config=report["config"],
            stages=tuple(StageTime(k, v["status"], v.get("seconds", 0.0)) for k, v in st.items()),
            skipped_stages=tuple(report.get("skipped_stages", ())), survey=report.get("survey", {}),
            pairs_scored=det.get("pairs_scored"), loops_proposed=det.get("loops"),
            verified=ver.get("verified"), accepted=ver.get("accepted"),
            loop_factors=graph.get("loop_factors"), loops_kept=graph.get("loops_kept"),
            consistency_m=both(mp.get("before", {}), mp.get("after", {}), "consistency_mean_m"),
            no_loops_because=st.get("submaps", {}).get("no_loops_because")
            or report.get("no_loops_because"),
            max_drift_pct=ev.get("navigation", {}).get("max_drift_pct"),
            paper_ap=ev.get("paper_protocol", {}).get("ap"),
            position_free_ap=ev.get("position_free_protocol", {}).get("ap"),
            candidate_ap=loops.get("candidates", {}).get("ap"),
            ate_m=both(ev.get("dr", {}), ev.get("optimised", {}), "ate_rmse_m"),
            rpe_m=both(ev.get("dr", {}), ev.get("optimised", {}), "rpe_trans_rmse_m"),
            rpe_delta_m=ev.get("dr", {}).get("rpe_delta_m"),
            verified_truth=truth(loops.get("verified")), kept_truth=truth(loops.get("kept")))

    @classmethod
    def load(cls, path: Path) -> "RunReport":
        """report.json of a run folder (or the file itself)."""
        path = Path(path)
        path = path / "report.json" if path.is_dir() else path
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except FileNotFoundError:
            raise BathyslamError(f"{path}: missing (is {path.parent} a finished `run` "
                                 "folder?)") from None
        except (ValueError, KeyError, TypeError) as err:
            raise BathyslamError(f"{path}: not a bathyslam report ({err})"[:300]) from None
