"""Comparisons: which of two fits of one dataset explains it better (answered at once, from the
stored per-trial log-likelihoods)."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CallerDep, SessionDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.comparisons import ComparisonCreate, ComparisonOut
from app.services import comparisons

router = APIRouter(prefix="/v1/comparisons", tags=["comparisons"])


@router.post(
    "",
    response_model=ComparisonOut,
    operation_id="create_comparison",
    summary="Compare two succeeded fits of one dataset: the likelihood-ratio test when one fixes what "
    "the other fits, Vuong's test otherwise",
    description="`a` is the first fit named, `b` the second. The test carries the Monte Carlo error of "
    "the log-likelihoods and says when that error, not the data, decides the verdict. "
    "Nothing is stored: the same request gets the same answer.",
    responses={404: PROBLEM, 409: PROBLEM, 422: PROBLEM},
)
def create_comparison(body: ComparisonCreate, session: SessionDep, caller: CallerDep) -> ComparisonOut:
    return comparisons.create(session, caller.lab_id, body)
