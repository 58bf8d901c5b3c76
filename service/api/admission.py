"""Admission of localize batches per key identity: one dependency, :data:`AdmittedBatch`, that every route
taking a batch to the workers uses (``POST /v1/localize``, ``POST /v1/localize/jobs``, and any later one).

It authenticates the caller (any valid key), then asks the shared rate limits
(:class:`~service.api.state.RateLimits`, per identity: batches per second, batches in flight, and the crash
back-off) before the body is read, so a refused batch costs the service almost nothing. Refused: 429
``rate-limited`` with ``Retry-After``. Admitted: the batch holds one concurrency slot until it is answered (sync)
or its job finishes (async, :meth:`Admission.detach`); its outcome is counted per identity in
``marloc_key_batches_total``.

Crash back-off: a batch whose worker died is a strike against its identity (:func:`strike`): the identity is
refused for 1, 2, 4, ... seconds per consecutive strike (at most ``crash_backoff_max_s``), so a client whose
batches crash the workers is throttled instead of being served forever; a batch that runs to completion
forgives the strikes (:func:`forgive`).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from .auth import DEV_IDENTITY, Caller, ClientCaller
from .problems import Problem, rate_limited

if TYPE_CHECKING:  # annotations only: the service builds the queue, whose jobs call back into this module
    from .service import Service

log = logging.getLogger("marloc.api")

CRASH_BACKOFF_BASE_S = 1.0

_WHY = {
    "rate": "this API key sends more localize batches per second than its limit ({rate:g}/s, burst {burst})",
    "concurrency": "this API key already has {conc} localize batches in flight (its limit)",
    "penalty": "this API key's recent batches crashed workers; it is backing off",
}


def identity_label(svc: Service, identity: str) -> str:
    """``identity`` as a metric label: a configured identity (or ``dev``), else ``other`` (bounded labels)."""
    return identity if identity == DEV_IDENTITY or identity in svc.settings.identity_names() else "other"


@dataclass
class Admission:
    """An admitted batch: its caller and its concurrency slot (released once, when the batch is answered).

    Attributes:
        caller: who sent it.
        outcome: what became of it (a result ``status`` or a problem slug); set by the route when it answers.
        slot: the id of its concurrency slot (:attr:`~service.api.state.RateDecision.slot`); a job carries it.
    """

    caller: Caller
    svc: Service
    outcome: str = ""
    slot: str = ""
    _open: bool = field(default=True, repr=False)
    _detached: bool = field(default=False, repr=False)

    async def close(self, outcome: str) -> None:
        """Release the slot and count ``outcome`` (once; later calls do nothing)."""
        if not self._open:
            return
        self._open = False
        await job_finished(self.svc, self.caller.identity, outcome, self.slot)

    def detach(self) -> None:
        """Hand the slot to the batch's job: the request's end no longer releases it; the job does when it
        finishes (:func:`job_finished`), on whichever replica runs it."""
        self._detached = True


async def admit_batch(request: Request, caller: ClientCaller) -> AsyncIterator[Admission]:
    """Dependency: admit one localize batch of ``caller`` or raise 429 ``rate-limited``."""
    svc: Service = request.app.state.service
    limits = svc.state.rate_limits
    decision = await run_in_threadpool(limits.acquire, caller.identity)
    if not decision.allowed:
        svc.metrics.key_refused.inc(identity_label(svc, caller.identity), decision.reason)
        log.info("rate limited", extra={"reason": decision.reason, "retry_after_s": decision.retry_after_s})
        why = _WHY.get(decision.reason, "over its limits").format(
            rate=limits.rate_per_s, burst=limits.burst, conc=limits.max_concurrent
        )
        raise rate_limited(f"{why}; retry after {decision.retry_after_s} s", decision.retry_after_s)
    adm = Admission(caller, svc, slot=decision.slot)
    outcome = "internal-error"
    try:
        yield adm
        outcome = adm.outcome or "answered"
    except Problem as p:
        outcome = p.slug
        raise
    finally:
        if not adm._detached:
            await adm.close(outcome)


AdmittedBatch = Annotated[Admission, Depends(admit_batch)]


def batch_outcome(res: Any) -> str:
    """A localize answer's outcome label: ``localized`` or ``not_localized``."""
    return "localized" if res.ecef_from_device is not None else "not_localized"


async def job_finished(svc: Service, owner: str, outcome: str, slot: str = "") -> None:
    """An admitted batch (or its job) finished with ``outcome``: count it and give back its owner's slot
    ``slot``. (A batch whose replica died never gets here: its slot comes back with the shared backend's slot
    lease.)"""
    svc.metrics.key_batches.inc(identity_label(svc, owner), outcome)
    try:
        await run_in_threadpool(svc.state.rate_limits.release, owner, slot)
    except Exception as exc:  # state backend gone: the slot comes back with its expiry
        log.warning("could not release a job's concurrency slot", extra={"error": type(exc).__name__})


async def strike(svc: Service, identity: str) -> int:
    """One more strike against ``identity`` (its batch crashed a worker); the seconds it is now refused."""
    seconds = await run_in_threadpool(
        svc.state.rate_limits.penalize, identity, CRASH_BACKOFF_BASE_S, svc.settings.crash_backoff_max_s
    )
    log.warning("worker crashed on this identity's batch: backing off", extra={"penalty_s": seconds})
    return max(1, int(-(-seconds // 1)))


async def forgive(svc: Service, identity: str) -> None:
    """``identity``'s batch ran to completion: forget its strikes."""
    await run_in_threadpool(svc.state.rate_limits.forgive, identity)


__all__ = [
    "Admission",
    "AdmittedBatch",
    "admit_batch",
    "batch_outcome",
    "forgive",
    "identity_label",
    "job_finished",
    "strike",
]
