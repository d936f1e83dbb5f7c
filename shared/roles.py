"""One of each role: which services may run only once, what counts as a second copy, and which copy stays.

A drone takes one drone agent, one commander and one safety monitor: a second commander would send its own
commands, a second agent would execute them. Vision workers may be many, but two with one instance id hold one
liveliness key and are counted as one, so each shares out the frames as if the other were not there.

Every service's :class:`shared.bus.Bus` runs the check at start, before the service subscribes or publishes:

1. Before declaring its own liveliness token it asks the router for the tokens of its role. A clash there is a copy
   already running: the new one stops with :class:`DuplicateRole` and was never visible to anybody.
2. It declares its token and watches its role for ``BusSettings.role_check_s`` (0.5 s by default). A clash that
   shows up then is a copy started at the same moment, which passed step 1 too: of the two, the one with the later
   start stamp (equal stamps: the greater session id) stops, and both agree which one that is.

After that window an instance never stops for a clash (a later copy meets it in step 1), so a clock that is off
on one host can only pick the loser of a race, never stop a service that is already running. ``skyhand status``
reports any clash that is live (copies from a version without this check, or two routers joined after each had
its own copy) as an error.

This module is the decision alone, on :class:`Claim` values; shared/bus.py asks Zenoh and applies it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final

from shared.keys import Service

# One per drone.
EXCLUSIVE: Final = frozenset({Service.DRONE_AGENT, Service.COMMANDER, Service.SAFETY_MONITOR})
# Many per drone, one per instance id.
UNIQUE_INSTANCE: Final = frozenset({Service.VISION_WORKER})

_ROLE_NAMES: Final = {Service.DRONE_AGENT: ("drone agent", "drone agents"),
                      Service.COMMANDER: ("commander", "commanders"),
                      Service.SAFETY_MONITOR: ("safety monitor", "safety monitors"),
                      Service.VISION_WORKER: ("vision worker", "vision workers")}


class DuplicateRole(RuntimeError):
    """A second copy of a role that runs only once: the message says which one runs and what to do."""


@dataclass(frozen=True)
class Claim:
    """One liveliness token: a service instance, when it started (wall clock) and its Zenoh session.

    A token without a mark (a process from before marks) has ``started_ns`` 0: it counts as the first started.
    """

    service: Service
    instance: str
    started_ns: int = 0
    session: str = ""

    @classmethod
    def of(cls, service: Service, instance: str, mark: str | None) -> Claim:
        if mark is None:
            return cls(service, instance)
        stamp, _, session = mark.partition("-")
        return cls(service, instance, int(stamp) if stamp.isdigit() else 0, session)

    @property
    def mark(self) -> str:
        """The token key's last part: what tells two sessions with one instance id apart."""
        return f"{self.started_ns}-{self.session}"

    @property
    def rank(self) -> tuple[int, str]:
        """Earlier start first; the session id breaks a tie the same way on every host."""
        return self.started_ns, self.session


def checked(service: Service) -> bool:
    """Whether ``service`` runs the check at start (recorders and emulators run any number of times)."""
    return service in EXCLUSIVE or service in UNIQUE_INSTANCE


def clashes(own: Claim, other: Claim) -> bool:
    """Whether ``other`` is a second copy of ``own``'s role (its own token is none)."""
    if other == own or other.service is not own.service:
        return False
    if own.service in EXCLUSIVE:
        return True
    return own.service in UNIQUE_INSTANCE and other.instance == own.instance


def yields_to(own: Claim, other: Claim) -> bool:
    """In a race (both tokens declared before either saw the other), whether ``own`` is the copy that stops."""
    return clashes(own, other) and other.rank < own.rank


def describe(drone: str, own: Claim, other: Claim, *, race: bool = False) -> str:
    """The refusal, for the operator: which copy runs, and what to change."""
    name = _ROLE_NAMES.get(own.service, (own.service.value, ""))[0]
    when = "started just before this one" if race else "on this router"
    if own.service in EXCLUSIVE:
        return (f"a {name} for drone {drone} is already running (instance {other.instance} {when}); "
                f"stop it or use --drone")
    return (f"a {name} with instance id {own.instance} is already running for drone {drone} ({when}); "
            f"stop it or give this one another --instance")


def refusal(drone: str, own: Claim, seen: Iterable[Claim], *, declared: bool) -> str | None:
    """Why ``own`` must not run, or None. Before declaring its token (``declared`` False) any clash is a copy
    already running; once declared, only a copy it yields to in a race counts (the other copy stops instead)."""
    for other in sorted(seen, key=lambda c: c.rank):
        if (yields_to(own, other) if declared else clashes(own, other)):
            return describe(drone, own, other, race=declared)
    return None


def clashes_among(drone: str, claims: Iterable[Claim]) -> list[str]:
    """Every live clash among ``claims``, one readable line each: what ``skyhand status`` reports as errors."""
    claims = set(claims)
    found: list[str] = []
    for service in sorted(EXCLUSIVE):
        copies = sorted((c for c in claims if c.service is service), key=lambda c: (c.instance, c.rank))
        if len(copies) > 1:
            found.append(f"{len(copies)} {_ROLE_NAMES[service][1]} alive for drone {drone} "
                         f"({', '.join(c.instance for c in copies)}): a drone takes one; stop all but one")
    for service in sorted(UNIQUE_INSTANCE):
        by_instance: dict[str, int] = {}
        for claim in claims:
            if claim.service is service:
                by_instance[claim.instance] = by_instance.get(claim.instance, 0) + 1
        for instance, count in sorted(by_instance.items()):
            if count > 1:
                found.append(f"{count} {_ROLE_NAMES[service][1]} alive with one instance id ({instance}): "
                             f"they count as one; stop one or give it another --instance")
    return found


class Presence:
    """Tokens in, an instance's coming and going out: an instance is alive while any copy of it holds a token, so
    the token of a copy that stops (or is refused) does not take a running one with it."""

    def __init__(self) -> None:
        self._marks: dict[str, set[str]] = {}

    def change(self, claim: Claim, alive: bool) -> bool | None:
        """True: ``claim.instance`` has just come; False: it has just gone; None: no change for its watchers."""
        held = self._marks.setdefault(claim.instance, set())
        before = bool(held)
        (held.add if alive else held.discard)(claim.mark)
        after = bool(held)
        if not after:
            del self._marks[claim.instance]
        return after if after != before else None
