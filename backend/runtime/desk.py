"""The intervention desk: the running session's events and human interventions, as they happen.

Per tick, :meth:`InterventionDesk.record` writes the router's transitions (trigger, decision,
resume) and the faults to the session's database events — a lasting fault once, when it starts,
never at frame rate — and opens a pending intervention when the router asks for an approved
human. An operator decides it with :meth:`approve` / :meth:`deny` (who and when is recorded);
the intervention is marked done when the arm leaves ``human_int`` after an approval, cancelled
when the router leaves it before one or the session ends.

Deciding is atomic: of two operators who decide the same pending intervention, the first wins
and the other's call fails with who decided it and when (the API answers 409); :meth:`resolved`
lists the running session's decided interventions so every operator's page shows them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from backend.runtime.executor import Executor, TickResult
from backend.runtime.status import box, num
from patchmon.contracts import ARMS
from patchmon.errors import PatchmonError

log = logging.getLogger(__name__)


def user_id(user: Mapping[str, Any] | None) -> int | None:
    return None if user is None else user.get("id")


def user_name(user: Mapping[str, Any] | None) -> str | None:
    return None if user is None else user.get("username")


class InterventionDesk:
    """See the module docstring. ``store``: a :class:`backend.data.store.Store` (None: nothing
    is persisted and interventions get negative ids); ``now``: the cell time events are
    stamped with (the newest snapshot's)."""

    def __init__(self, store, now: Callable[[], float]) -> None:
        self.store = store
        self._now = now
        self._lock = threading.RLock()
        self.session_id: int | None = None
        self._executor: Executor | None = None
        self._open: dict[str, int] = {}  # arm → pending/approved intervention id
        self._status_of: dict[int, str] = {}
        self._info: dict[int, dict[str, Any]] = {}  # id → t, mode, box, skill
        self._this_session: set[int] = set()
        self._ongoing_faults: set[tuple[str | None, str]] = set()
        self.last_trigger: dict[str, Any] | None = None
        self._triggered: dict[str, float] = {}  # arm → session time its latched trigger rose
        self._resolved: dict[int, dict[str, Any]] = {}  # this session's decided interventions

    # the session ---------------------------------------------------------------------
    def begin(self, session_id: int | None, executor: Executor) -> None:
        with self._lock:
            self.session_id = session_id
            self._executor = executor
            self._this_session = set()
            self._open.clear()
            self._triggered.clear()
            self._resolved.clear()

    def end(self) -> int:
        """Cancel what is still open (pending, or approved and not yet done: the episode ended
        under it); the number of interventions the session opened."""
        with self._lock:
            self._executor = None
            for iid in list(self._open.values()):
                st = self._status_of.get(iid)
                if st in ("pending", "approved"):
                    self._status_of[iid] = "cancelled"
                    why = "the episode ended" + (" while it ran" if st == "approved" else "")
                    self._close(iid, "cancelled", None, why)
            self._open.clear()
            return len(self._this_session)

    # reading -------------------------------------------------------------------------
    def pending_of(self, arm: str) -> int | None:
        iid = self._open.get(arm)
        return iid if iid is not None and self._status_of.get(iid) == "pending" else None

    def pending(self) -> list[dict[str, Any]]:
        return [
            {"id": i, "arm": a, "session_id": self.session_id, **self._info.get(i, {})}
            for a, i in self._open.items()
            if self._status_of.get(i) == "pending"
        ]

    def triggered_at(self, arm: str) -> float | None:
        """The session time the arm's latched trigger rose (None: not latched)."""
        return self._triggered.get(arm)

    def resolved(self) -> list[dict[str, Any]]:
        """The running session's decided interventions, oldest first: id, arm, status
        (approved, denied, done), by (the deciding operator's name), at (ISO-8601 UTC)."""
        with self._lock:
            return [dict(r) for r in self._resolved.values()]

    # operator actions ----------------------------------------------------------------
    def approve(self, intervention_id: int, *, user: Mapping[str, Any] | None = None) -> dict:
        """Approve a pending human intervention: the simulated human starts next tick. The
        check and the decision are one step: a second decision fails (ValueError)."""
        with self._lock:
            arm = self._pending_arm(intervention_id)
            ex = self._executor
            if ex is None:
                raise ValueError(
                    "no episode is running; the intervention can no longer be approved"
                )
            ex.approve(arm)
            self._status_of[intervention_id] = "approved"
            self._decided(intervention_id, arm, "approved", user)
        out = self._close(intervention_id, "approved", user, "")
        self._stamp(intervention_id, out)
        self.event(
            arm,
            "approval",
            {"intervention": intervention_id, "approved": True, "by": user_name(user)},
        )
        return out

    def deny(
        self, intervention_id: int, *, user: Mapping[str, Any] | None = None, reason: str = ""
    ) -> dict:
        """Deny a pending human intervention: the arm stays held (the router decides next)."""
        why = reason or "denied by the operator"
        with self._lock:
            arm = self._pending_arm(intervention_id)
            ex = self._executor
            if ex is not None:
                ex.deny(arm, why)
            self._status_of[intervention_id] = "denied"
            self._open.pop(arm, None)
            self._decided(intervention_id, arm, "denied", user)
        out = self._close(intervention_id, "denied", user, why)
        self._stamp(intervention_id, out)
        self.event(
            arm,
            "approval",
            {
                "intervention": intervention_id,
                "approved": False,
                "by": user_name(user),
                "reason": why,
            },
        )
        return out

    def event(self, arm: str | None, kind: str, data: dict) -> None:
        """One event of the running session, stamped with the newest cell time."""
        sid = self.session_id
        if self.store is not None and sid is not None:
            self.store.add_events(sid, [{"t": self._now(), "arm": arm, "kind": kind, "data": data}])

    # per tick ------------------------------------------------------------------------
    def record(self, res: TickResult) -> None:
        """The tick's transitions, faults and interventions to the database (never per frame)."""
        sid = self.session_id
        evs: list[dict[str, Any]] = []
        for e in res.events:
            if e.to_mode != "run" and e.from_mode == "run" and e.failsafe:
                kind = "failsafe"  # held because the monitor could not decide: not a detection
            elif e.to_mode != "run" and e.from_mode == "run":
                kind = "trigger"
                self.last_trigger = {"arm": e.arm, "t": e.t, "session_id": sid}
            elif e.to_mode == "run":
                kind = "resume"
            else:
                kind = "decision"
            if kind in ("trigger", "failsafe"):
                self._triggered.setdefault(e.arm, float(e.t))
            elif kind == "resume":
                self._triggered.pop(e.arm, None)
            evs.append(
                {
                    "t": float(e.t),
                    "arm": e.arm,
                    "kind": kind,
                    "data": {
                        "from": e.from_mode,
                        "to": e.to_mode,
                        "reason": e.reason,
                        "seq": int(e.seq),
                        "rho": num(e.rho),
                        "box": box(e.box),
                        "failsafe": bool(e.failsafe),
                        "monitor": e.monitor,
                        "skill": e.skill,
                        "actor": e.actor,
                    },
                }
            )
        ongoing = set()
        for f in res.faults:  # a fault that lasts (a silent arm) is stored once, when it starts
            key = (f.arm, f.kind)
            ongoing.add(key)
            if key in self._ongoing_faults:
                continue
            evs.append(
                {
                    "t": float(f.t),
                    "arm": f.arm,
                    "kind": "fault",
                    "data": {"kind": f.kind, "message": f.message},
                }
            )
        self._ongoing_faults = ongoing
        for arm in ARMS:
            self._track_human(arm, res)
        if evs and self.store is not None and sid is not None:
            self.store.add_events(sid, evs)

    def _track_human(self, arm: str, res: TickResult) -> None:
        d = res.decisions[arm]
        iid = self._open.get(arm)
        if d.mode == "human_int" and d.extras.get("approval") == "pending" and iid is None:
            b = box(d.target_box)
            sid = self.session_id
            if self.store is not None and sid is not None:
                iid = self.store.open_intervention(
                    session_id=sid,
                    arm=arm,
                    t=float(res.frame.t),
                    mode=d.mode,
                    box=b,
                    data={"skill": d.skill, "reason": d.reason},
                )
            else:
                iid = -(len(self._status_of) + 1)
            with self._lock:
                self._open[arm] = iid
                self._status_of[iid] = "pending"
                self._this_session.add(iid)
                self._info[iid] = {
                    "t": float(res.frame.t),
                    "mode": d.mode,
                    "box": b,
                    "skill": d.skill,
                    "status": "pending",
                }
        elif d.mode == "human_int" and iid is not None and d.extras.get("approval") == "approved":
            with self._lock:  # the executor approved it itself (``approve_after_s``)
                auto = self._status_of.get(iid) == "pending"
                if auto:
                    self._status_of[iid] = "approved"
                    self._decided(iid, arm, "approved", None)
            if auto:
                why = "approved automatically (the cell approves after approve_after_s)"
                self._stamp(iid, self._close(iid, "approved", None, why))
                self.event(arm, "approval", {"intervention": iid, "approved": True, "by": None})
        elif d.mode != "human_int" and iid is not None:
            with self._lock:
                self._open.pop(arm, None)
                st = self._status_of.get(iid)
            if st == "pending":
                self._status_of[iid] = "cancelled"
                self._close(iid, "cancelled", None, f"the router left human_int ({d.mode})")
            elif st == "approved":
                self._status_of[iid] = "done"
                with self._lock:
                    if iid in self._resolved:
                        self._resolved[iid]["status"] = "done"
                try:
                    self._close(
                        iid, "done", None,
                        f"the intervention finished; arm in {d.mode}"
                        + (" (resumed: evidence cleared)" if d.mode == "run" else
                           " until the evidence clears"),
                    )  # fmt: skip
                except (PatchmonError, ValueError, LookupError) as exc:
                    log.warning("intervention %s could not be marked done: %s", iid, exc)

    # helpers -------------------------------------------------------------------------
    def _pending_arm(self, intervention_id: int) -> str:
        with self._lock:
            st = self._status_of.get(intervention_id)
            arm = next((a for a, i in self._open.items() if i == intervention_id), None)
        if st is None:
            if self.store is not None and self.store.get_intervention(intervention_id) is not None:
                raise ValueError(
                    f"intervention {intervention_id} is not pending in the running episode"
                )
            raise LookupError(f"no intervention {intervention_id}")
        if st != "pending" or arm is None:
            r = self._resolved.get(intervention_id)
            if r is not None and r.get("by"):
                verb = "denied" if r["status"] == "denied" else "approved"
                raise ValueError(
                    f"intervention {intervention_id} is {st}, not pending: {verb} by {r['by']} "
                    f"at {r['at']}"
                )
            raise ValueError(f"intervention {intervention_id} is {st}, not pending")
        return arm

    def _decided(self, iid: int, arm: str, status: str, user) -> None:
        """Note a decision (under the lock, with the wall time; the store's stamp replaces
        it)."""
        at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self._resolved[iid] = {
            "id": iid,
            "arm": arm,
            "status": status,
            "by": user_name(user),
            "at": at,
        }

    def _stamp(self, iid: int, row: Mapping[str, Any]) -> None:
        at = row.get("decided_at")
        if at:
            with self._lock:
                if iid in self._resolved:
                    self._resolved[iid]["at"] = str(at)

    def _close(self, iid: int, status: str, user, reason: str) -> dict:
        if self.store is None or iid < 0:
            return {"id": iid, "status": status, "reason": reason}
        return self.store.close_intervention(
            iid, status=status, user_id=user_id(user), reason=reason
        )


__all__ = ["InterventionDesk", "user_id", "user_name"]
