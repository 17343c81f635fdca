"""Quotas per lab (app/services/quotas.py): a lab reads its own limits and use; an admin reads and
sets any lab's (audited as "lab.quotas")."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from app.api.deps import AdminDep, CallerDep, SessionDep, SettingsDep, StoreDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.quotas import QuotaOverrides, QuotasOut
from app.services import quotas

router = APIRouter(tags=["quotas"])
LAB = Path(description="the lab's id or name")


@router.get(
    "/v1/quotas",
    response_model=QuotasOut,
    operation_id="get_quotas",
    summary="Your lab's quotas: each limit, where it comes from, and your use now",
)
def get_quotas(session: SessionDep, store: StoreDep, settings: SettingsDep, caller: CallerDep) -> QuotasOut:
    return quotas.of_caller(session, store, caller.lab_id, quotas.policy(settings))


@router.get(
    "/v1/admin/labs/{lab}/quotas",
    response_model=QuotasOut,
    operation_id="get_lab_quotas",
    tags=["admin"],
    summary="A lab's quotas and use (admin)",
    responses={403: PROBLEM, 404: PROBLEM},
)
def get_lab_quotas(
    lab: Annotated[str, LAB], session: SessionDep, store: StoreDep, settings: SettingsDep, admin: AdminDep
) -> QuotasOut:
    return quotas.of_lab(session, store, lab, quotas.policy(settings))


@router.put(
    "/v1/admin/labs/{lab}/quotas",
    response_model=QuotasOut,
    operation_id="set_lab_quotas",
    tags=["admin"],
    summary="Set a lab's quota overrides, replacing its previous ones (admin; audited)",
    description="A quota left out, or null, takes its setting (IRC_QUOTA_…). `{}` clears every override.",
    responses={403: PROBLEM, 404: PROBLEM, 422: PROBLEM},
)
def set_lab_quotas(
    lab: Annotated[str, LAB],
    body: QuotaOverrides,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    admin: AdminDep,
) -> QuotasOut:
    return quotas.set_overrides(session, store, lab, body, admin.key_id, quotas.policy(settings))
