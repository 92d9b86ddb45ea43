"""Pacing rules: the bounded-lag gate over paced participants and the wall-clock pacer."""

from __future__ import annotations

import pytest

from simulator.pacing import ClockSchedule, PaceGate, WallPacer, follower_lags, participant_name


class TestPaceGate:
    def test_no_participants_never_blocks(self) -> None:
        """With nobody paced the clock runs free."""
        assert PaceGate().decide(100.0, [], {}, wall=0.0).allowed

    def test_clock_stops_at_awaiting_plus_lag(self) -> None:
        """A participant awaiting t lets the clock reach t + lag and no further."""
        gate = PaceGate(lag=0.05)
        acks = {"a": 1.0}
        assert gate.decide(1.05, ["a"], acks, wall=0.0).allowed
        held = gate.decide(1.06, ["a"], acks, wall=0.0)
        assert not held.allowed
        assert held.blockers == ("a",)
        assert held.limit == pytest.approx(1.05)

    def test_slowest_participant_sets_the_limit(self) -> None:
        """The minimum awaiting over live participants bounds the clock."""
        gate = PaceGate(lag=0.0)
        decision = gate.decide(2.0, ["a", "b"], {"a": 5.0, "b": 1.5}, wall=0.0)
        assert not decision.allowed
        assert decision.blockers == ("b",)
        assert gate.decide(1.5, ["a", "b"], {"a": 5.0, "b": 1.5}, wall=0.0).allowed

    def test_acks_of_dead_participants_are_ignored(self) -> None:
        """Only participants whose liveliness token is present pace the clock."""
        gate = PaceGate(lag=0.0)
        assert gate.decide(9.0, ["a"], {"a": 10.0, "gone": 1.0}, wall=0.0).allowed

    def test_live_participant_without_ack_holds_the_clock_near_zero(self) -> None:
        """A participant that has not acknowledged yet counts as awaiting 0."""
        gate = PaceGate(lag=0.05)
        assert gate.decide(0.05, ["a"], {}, wall=0.0).allowed
        assert not gate.decide(0.06, ["a"], {}, wall=0.0).allowed

    def test_stalled_participant_is_skipped_until_it_acks_again(self) -> None:
        """Blocking for longer than the stall timeout gets a participant skipped; a new ack
        brings it back."""
        gate = PaceGate(lag=0.0, stall_timeout=2.0)
        acks = {"a": 1.0}
        assert not gate.decide(1.01, ["a"], acks, wall=10.0).allowed
        assert not gate.decide(1.01, ["a"], acks, wall=11.9).allowed
        skipped = gate.decide(1.01, ["a"], acks, wall=12.1)
        assert skipped.allowed and skipped.skipped == ("a",)
        assert gate.decide(50.0, ["a"], acks, wall=12.2).allowed  # still skipped
        resumed = gate.decide(50.0, ["a"], {"a": 3.0}, wall=12.3)
        assert resumed.resumed == ("a",)
        assert not resumed.allowed

    def test_progressing_participant_is_never_skipped(self) -> None:
        """Each new ack restarts the stall timer, even when it is still behind."""
        gate = PaceGate(lag=0.0, stall_timeout=1.0)
        for k in range(10):
            decision = gate.decide(100.0, ["a"], {"a": float(k)}, wall=0.9 * k)
            assert not decision.allowed
            assert not decision.skipped

    def test_stall_deadline_is_reported(self) -> None:
        """The gate tells when the current blocker would be skipped."""
        gate = PaceGate(lag=0.0, stall_timeout=2.0)
        assert gate.next_deadline(0.0) is None
        gate.decide(5.0, ["a"], {"a": 1.0}, wall=3.0)
        assert gate.next_deadline(3.0) == pytest.approx(5.0)

    def test_the_lock_step_steps_on_once_the_leaders_acked(self) -> None:
        """With follower lags the world may step to the next stamp as soon as the nav planner
        acked it, while the controller still finishes its tick; one step further, both hold it."""
        gate = PaceGate(lag=0.0, lag_of=follower_lags({"controller-robot1", "world_model"}, 0.05))
        live = ["controller-robot1", "nav_planner-robot1", "world_model"]
        acks = {"controller-robot1": 1.0, "nav_planner-robot1": 1.05, "world_model": 1.0}
        for target in (1.01, 1.02, 1.03, 1.04, 1.05):
            assert gate.decide(target, live, acks, wall=0.0, published=1.0).allowed
        held = gate.decide(1.06, live, acks, wall=0.0, published=1.0)
        assert not held.allowed and set(held.blockers) == set(live)
        early = gate.decide(1.01, live, {**acks, "nav_planner-robot1": 1.0}, wall=0.0, published=1.0)
        assert not early.allowed and early.blockers == ("nav_planner-robot1",)  # the leader has not acked

    def test_a_loop_waiting_for_a_stamp_not_sent_is_never_skipped(self) -> None:
        """A loop that acked a stamp the clock has not sent yet waits for the world: it holds the
        next step but is not stalled; the loop the clock waits for is."""
        gate = PaceGate(lag=0.0, stall_timeout=2.0, lag_of=follower_lags({"controller-robot1", "world_model"}, 0.05))
        live = ["controller-robot1", "nav_planner-robot1"]
        acks = {"controller-robot1": 1.0, "nav_planner-robot1": 1.05}
        assert not gate.decide(1.06, live, acks, wall=10.0, published=1.0).allowed
        late = gate.decide(1.06, live, acks, wall=12.5, published=1.0)
        assert late.skipped == ("controller-robot1",) and late.blockers == ("nav_planner-robot1",)
        gate = PaceGate(lag=0.0, stall_timeout=2.0)
        assert not gate.decide(1.06, ["a"], {"a": 1.05}, wall=10.0, published=1.0).allowed
        assert gate.decide(1.06, ["a"], {"a": 1.05}, wall=12.5, published=1.0).skipped == ()
        assert gate.decide(1.06, ["a"], {"a": 1.05}, wall=10.0, published=1.05).skipped == ()
        assert gate.decide(1.06, ["a"], {"a": 1.05}, wall=12.6, published=1.05).skipped == ("a",)

    def test_only_the_loops_that_say_they_follow_lag(self) -> None:
        lag = follower_lags({"controller-robot2"}, 0.05)
        names = ("nav_planner-robot2", "controller-robot2", "world_model", "my-driver")
        assert [lag(n) for n in names] == [0.0, 0.05, 0.0, 0.0]


class TestWallPacer:
    def test_max_speed_never_waits(self) -> None:
        """speed None runs as fast as possible."""
        pacer = WallPacer(None)
        assert pacer.delay(0.0, 0.0) == 0.0
        assert pacer.delay(100.0, 0.0) == 0.0

    def test_holds_the_real_time_factor(self) -> None:
        """At speed 2, one sim second is due half a wall second after the anchor."""
        pacer = WallPacer(2.0)
        assert pacer.delay(10.0, 100.0) == 0.0
        assert pacer.delay(11.0, 100.1) == pytest.approx(0.4)
        assert pacer.delay(11.0, 100.6) == 0.0

    def test_reanchors_instead_of_bursting_after_a_hold(self) -> None:
        """Falling far behind (a slow participant) restarts the schedule from now."""
        pacer = WallPacer(1.0, max_behind=0.25)
        pacer.delay(0.0, 0.0)
        assert pacer.delay(1.0, 5.0) == 0.0  # 4 s late: re-anchored
        assert pacer.delay(1.5, 5.0) == pytest.approx(0.5)


def test_participant_names_come_from_either_key() -> None:
    """Ack keys and liveliness keys map to the same participant name."""
    assert participant_name("pace/controller-robot1") == "controller-robot1"
    assert participant_name("alive/pace/controller-robot1") == "controller-robot1"


class TestClockSchedule:
    def test_publishes_only_awaited_stamps_and_heartbeats(self) -> None:
        """Between a loop's acks nothing is published but the heartbeat; the awaited stamp is."""
        s = ClockSchedule(heartbeat=0.1)
        assert s.due(0.0, ["nav"], {})[0]  # a newcomer waits for its first sample
        s.published(0.0)
        acks = {"nav": 0.05}
        assert [t for t in (0.01, 0.02, 0.03, 0.04) if s.due(t, ["nav"], acks)[0]] == []
        assert s.due(0.05, ["nav"], acks)[0]
        s.published(0.05)
        assert not s.due(0.06, ["nav"], acks)[0]  # already served: it acks again before it is due
        assert s.due(0.15, ["nav"], {"nav": 1.0})[0]  # the heartbeat
        s.published(0.15)
        assert not s.due(0.15, ["nav"], {"nav": 0.15})[0]  # never the same stamp twice

    def test_an_ack_for_a_stamp_already_reached_is_served_at_once(self) -> None:
        """With a lag the world may be past what a loop asks for: the present stamp is due."""
        s = ClockSchedule(heartbeat=10.0)
        s.published(0.0)
        assert s.due(0.08, ["nav"], {"nav": 0.05})[0]

    def test_input_driven_participants_hold_the_stamp_until_they_handled_it(self) -> None:
        """A stamp is published only once the pose service has acked past its inputs of it."""
        s = ClockSchedule(heartbeat=10.0, stall_timeout=2.0)
        s.published(0.0)
        acks = {"nav": 0.05, "pose": 0.040001}
        assert s.due(0.05, ["nav"], acks, ["pose"], wall=0.0) == (False, [])
        acks["pose"] = 0.050001
        assert s.due(0.05, ["nav"], acks, ["pose"], wall=0.1) == (True, [])

    def test_a_stalled_input_participant_is_passed_over_until_it_acks(self) -> None:
        """One that holds the clock longer than the stall timeout is reported and passed over."""
        s = ClockSchedule(heartbeat=10.0, stall_timeout=2.0)
        s.published(0.0)
        acks = {"nav": 0.05, "pose": 0.0}
        assert s.due(0.05, ["nav"], acks, ["pose"], wall=10.0) == (False, [])
        assert s.due(0.05, ["nav"], acks, ["pose"], wall=12.5) == (True, ["pose"])
        s.published(0.05)
        acks["nav"] = 0.1
        assert s.due(0.1, ["nav"], acks, ["pose"], wall=12.6) == (True, [])  # still passed over
        acks["pose"] = 0.02
        assert s.due(0.11, ["nav"], {**acks, "nav": 0.11}, ["pose"], wall=12.7) == (False, [])  # acked again: held again

    def test_the_lock_step_holds_a_stamp_for_loops_still_on_an_earlier_tick(self) -> None:
        """`lagging`: the loops awaiting a stamp before `now`, but for skipped ones and newcomers."""
        s = ClockSchedule()
        acks = {"controller-robot1": 1.0, "nav_planner-robot1": 1.05, "world_model": 1.1}
        ticking = [*acks, "newcomer"]
        assert s.lagging(1.05, ticking, acks) == ["controller-robot1"]
        assert s.lagging(1.05, ticking, acks, skipped={"controller-robot1"}) == []
        assert s.lagging(1.05, ticking, {**acks, "controller-robot1": 1.05}) == []
