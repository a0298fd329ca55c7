"""``/api/v1/silences``: Alertmanager-style silences (matchers and a window) that suppress notification."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from tod_common.problems import ProblemError, responses, unprocessable
from tod_detector.api.deps import Repo, Writer
from tod_detector.repository import SilenceLimit
from tod_detector.silencing import SILENCE_ID_PATTERN, Silence, SilenceList, SilenceSpec

router = APIRouter(prefix="/api/v1/silences", tags=["silences"])
SilenceId = Annotated[str, Path(pattern=SILENCE_ID_PATTERN)]


@router.get("", summary="List silences", description="Newest first, expired ones included (kept 30 days).")
def list_silences(repo: Repo) -> SilenceList:
    return SilenceList(items=repo.silences())


@router.post(
    "",
    summary="Create a silence",
    description="Matchers (all must match) on `vehicle_id`, `kind`, `severity`, `intersection_id`; `isRegex` "
    "anchors the value as a regular expression (at most 3 quantifiers, no quantified group), `isEqual: false` "
    "negates. Matching alerts are still stored and shown, list the silence in `lifecycle.silenced_by`, and "
    "are not sent to webhook receivers. `createdBy` is the principal of the bearer token.",
    status_code=201,
    responses=responses(401, 403, 409, 413, 422),
)
def create_silence(body: SilenceSpec, repo: Repo, actor: Writer) -> Silence:
    try:
        return repo.add_silence(body, actor)
    except SilenceLimit as exc:
        raise ProblemError(409, str(exc)) from None
    except ValueError as exc:
        raise unprocessable([{"name": "endsAt", "reason": str(exc)}]) from None


@router.get("/{silence_id}", summary="One silence", responses=responses(404, 422))
def get_silence(silence_id: SilenceId, repo: Repo) -> Silence:
    silence = repo.get_silence(silence_id)
    if silence is None:
        raise ProblemError(404, f"no silence with id {silence_id}")
    return silence


@router.delete("/{silence_id}", summary="Expire a silence", responses=responses(401, 403, 404, 422),
               description="Ends it now (it stays listed as expired); the alerts it silenced record who ended it.")
def expire_silence(silence_id: SilenceId, repo: Repo, actor: Writer) -> Silence:
    silence = repo.expire_silence(silence_id, actor)
    if silence is None:
        raise ProblemError(404, f"no silence with id {silence_id}")
    return silence
