"""One axis's position frame: the single owner of what was sent, what was given up and where
the slave is told to go.

The knob's travel since its origin (measured by the segmenter) splits into three parts:

    travel = sent + given_up + in_flight + pending

`sent` is the sum of the steps the slave acknowledged, `given_up` the travel that will never
move the slave (refused by it, or re-based after a fault or a slave restart), `in_flight` the
steps sent and not yet acknowledged (`dispatch` / `land`; at most one, or two with look-ahead)
and `pending` the rest, carried into the next step. The slave's frame is `offset_mu` away from
ours: a step's absolute target is `offset_mu + sent_mu + in_flight_mu + delta`, and `anchor()`
sets the offset from the slave's reported target at each fresh handshake.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class AxisFrame:
    offset_mu: float = 0.0  # the slave's target when our sent travel was 0
    sent_mu: float = 0.0  # sum of committed (acknowledged) steps
    given_up_mu: float = 0.0  # signed travel that will never be sent
    in_flight_mu: float = 0.0  # sent, not yet acknowledged
    lost_mu: dict[str, float] = field(default_factory=dict)  # |travel| given up, by why
    epoch: int = 0  # counts re-bases: marks on the old pending are void after one

    def pending(self, travel_mu: float) -> float:
        """Travel not yet sent nor given up: carried into the next step."""
        return travel_mu - self.sent_mu - self.given_up_mu - self.in_flight_mu

    def target_mu(self, delta_mu: float) -> float:
        """The slave-frame target of a step of `delta_mu` sent now (behind those in flight)."""
        return self.offset_mu + self.sent_mu + self.in_flight_mu + delta_mu

    @property
    def commanded_mu(self) -> float:
        """Where the slave is told to go once the steps in flight are done (its frame)."""
        return self.target_mu(0.0)

    def master_mu(self, travel_mu: float) -> float:
        """Where the knob is, in the slave's frame (what a step log compares the slave with)."""
        return self.offset_mu + travel_mu - self.given_up_mu

    def anchor(self, slave_target_mu: float) -> None:
        """A fresh handshake: from now on the sent travel continues at the slave's target."""
        self.offset_mu = slave_target_mu - self.sent_mu

    def dispatch(self, delta_mu: float) -> None:
        """A step of `delta_mu` was sent: in flight until `land` (then commit or give up)."""
        self.in_flight_mu += delta_mu

    def land(self, delta_mu: float) -> None:
        """The step's ack came (or the slave lost it): no longer in flight."""
        self.in_flight_mu -= delta_mu

    def commit(self, delta_mu: float) -> None:
        self.sent_mu += delta_mu

    def executed(self, delta_mu: float) -> None:
        """A step in flight was acknowledged as executed (done, or faulted after moving)."""
        self.land(delta_mu)
        self.commit(delta_mu)

    def refused(self, delta_mu: float, why: str) -> None:
        """A step in flight was refused by the slave: its travel never moves it."""
        self.land(delta_mu)
        self.give_up(delta_mu, why)

    def recall(self, delta_mu: float) -> None:
        """A step in flight will never be acknowledged (the slave lost it): pending again."""
        self.land(delta_mu)

    def give_up(self, delta_mu: float, why: str) -> None:
        """This travel must never move the slave (it would be a late jump)."""
        self.given_up_mu += delta_mu
        if delta_mu:
            self.lost_mu[why] = self.lost_mu.get(why, 0.0) + abs(delta_mu)

    def rebase(self, travel_mu: float, why: str) -> float:
        """Give up all pending travel (after a fault, a slave restart, a source fault); returns
        what was given up."""
        pending = self.pending(travel_mu)
        self.give_up(pending, why)
        self.epoch += 1
        return pending

    def lost_total_mu(self, exclude: tuple[str, ...] = ()) -> float:
        return sum(v for k, v in self.lost_mu.items() if k not in exclude)

    def lost_rounded(self, digits: int = 6) -> dict[str, float]:
        """The travel given up by why, rounded for a log line or a status report."""
        return {k: round(v, digits) for k, v in self.lost_mu.items()}

    def lost_why(self, exclude: tuple[str, ...] = ()) -> str:
        """The travel given up by why, as one line ("FAULT 1.500, GAVE_UP 2.000")."""
        return ", ".join(
            f"{k} {v:.3f}" for k, v in sorted(self.lost_mu.items()) if k not in exclude
        )
