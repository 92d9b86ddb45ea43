"""Unit tests of the logger's pure ordering (services.logger.sequencer): reorder by sim time, the
hold of a restarted logger, the history gap it asks for, and what it refuses. Wall time is passed
in, the sink is the real CsvLog on a temporary file; no bus."""

from __future__ import annotations

from pathlib import Path

from bus_schema.messages import ItemLog
from services.logger.csvlog import CsvLog
from services.logger.sequencer import ASK_PERIOD, REORDER, REPLAY_WAIT, Refusal, Sequencer


def item_log(stamp: float, red: int = 0, blue: int = 0) -> ItemLog:
    return ItemLog(
        stamp=stamp, red_count=red, green_count=0, blue_count=blue, total_count=red + blue,
        red_value=5 * red, green_value=0, blue_value=15 * blue, total_value=5 * red + 15 * blue,
    )  # fmt: skip


def stamps(path: Path) -> list[str]:
    return [line.rsplit(",", 1)[1] for line in path.read_text().splitlines()[1:]]


def ticks(first: int, last: int, red: int = 0) -> list[ItemLog]:
    """Item logs at ticks first..last (0.1 s apart) with `red` red items delivered."""
    return [item_log(round(i * 0.1, 1), red=red) for i in range(first, last + 1)]


class TestReorder:
    def test_rows_wait_out_the_reorder_window(self, tmp_path: Path) -> None:
        """A row is written only once it has waited REORDER of wall time."""
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            for msg in ticks(1, 3):
                seq.add(msg, now=0.0)
            assert seq.flush(now=REORDER / 2) == []
            assert csv.counter == 0
            seq.flush(now=REORDER)
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300"]

    def test_late_arrivals_are_written_in_sim_time_order(self, tmp_path: Path) -> None:
        """Messages that arrive out of order within the window become rows sorted by stamp."""
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            msgs = ticks(1, 4)
            for msg in (msgs[2], msgs[0], msgs[3], msgs[1]):
                seq.add(msg, now=0.0)
            seq.flush(now=10.0, everything=True)
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300", "0.400"]

    def test_a_row_older_than_the_file_is_refused_as_late(self, tmp_path: Path) -> None:
        """A message stamped before a row already written is refused as late, not logged."""
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            for msg in ticks(1, 3):
                seq.add(msg, now=0.0)
            seq.flush(now=1.0)
            seq.add(item_log(0.15), now=1.0)
            refused = seq.flush(now=2.0)
        assert [(r.msg.stamp, r.refusal) for r in refused] == [(0.15, Refusal.LATE)]
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300"]

    def test_an_implausible_message_is_refused_with_its_reason(self, tmp_path: Path) -> None:
        """A message whose total is not the sum of its colours is refused and named implausible."""
        bad = item_log(0.1, red=1).model_copy(update={"total_count": 7})
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            seq.add(bad, now=0.0)
            refused = seq.flush(now=1.0)
        assert len(refused) == 1
        assert refused[0].refusal is Refusal.IMPLAUSIBLE
        assert "total_count 7" in refused[0].why

    def test_a_change_waits_for_confirmation(self, tmp_path: Path) -> None:
        """A row that raises the totals waits until a later one within a tick confirms it."""
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            for msg in ticks(1, 2):
                seq.add(msg, now=0.0)
            seq.add(item_log(0.3, red=1), now=0.0)
            seq.flush(now=1.0)
            assert csv.counter == 2  # the raise at 0.3 s is held: nothing after it yet
            seq.add(item_log(0.4, red=1), now=1.0)
            seq.flush(now=2.0)
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300", "0.400"]

    def test_the_final_flush_writes_what_arrived(self, tmp_path: Path) -> None:
        """On stop every buffered message is decided at once, without waiting."""
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            for msg in ticks(1, 3):
                seq.add(msg, now=100.0)
            seq.flush(now=100.0, everything=True)
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300"]


class TestRestart:
    def restarted(self, tmp_path: Path, last: int) -> CsvLog:
        """A CsvLog on a file that already holds ticks 1..last."""
        with CsvLog(tmp_path / "log.csv") as csv:
            for msg in ticks(1, last):
                csv.append(msg)
        return CsvLog(tmp_path / "log.csv").open()

    def test_a_fresh_logger_never_holds(self, tmp_path: Path) -> None:
        """An empty file has no rows to leave a gap after: nothing is held, no history is asked."""
        with CsvLog(tmp_path / "log.csv") as csv:
            seq = Sequencer(csv, now=0.0)
            seq.add(item_log(5.0), now=0.0)
            assert not seq.holding(now=0.0)
            assert seq.history_gap(now=0.0) is None

    def test_a_gap_is_held_and_asked_for(self, tmp_path: Path) -> None:
        """After a restart, a first new row that leaves a gap is held, and the gap between the
        file's last row and it is what to fetch."""
        csv = self.restarted(tmp_path, last=3)
        try:
            seq = Sequencer(csv, now=0.0)
            seq.add(item_log(1.0), now=0.0)
            assert seq.holding(now=1.0)
            assert seq.history_gap(now=1.0) == (0.3, 1.0)
            seq.flush(now=1.0)
            assert csv.counter == 3  # still held
        finally:
            csv.close()

    def test_history_is_asked_at_most_once_per_period(self, tmp_path: Path) -> None:
        """While the gap stays, the next ask comes only ASK_PERIOD later."""
        csv = self.restarted(tmp_path, last=3)
        try:
            seq = Sequencer(csv, now=0.0)
            seq.add(item_log(1.0), now=0.0)
            assert seq.history_gap(now=1.0) is not None
            assert seq.history_gap(now=1.0 + ASK_PERIOD / 2) is None
            assert seq.history_gap(now=1.0 + ASK_PERIOD) is not None
        finally:
            csv.close()

    def test_the_history_fills_the_gap(self, tmp_path: Path) -> None:
        """History rows before the held one fill the gap; the rows are then written in order, and
        history rows at or after the held one are left to the live stream."""
        csv = self.restarted(tmp_path, last=3)
        try:
            seq = Sequencer(csv, now=0.0)
            seq.add(item_log(0.7), now=0.0)
            gap = seq.history_gap(now=1.0)
            assert gap == (0.3, 0.7)
            seq.add_history(ticks(4, 8), until=gap[1], now=1.0)
            assert not seq.holding(now=1.0)
            seq.flush(now=1.0 + REORDER, everything=False)
        finally:
            csv.close()
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300", "0.400", "0.500", "0.600", "0.700"]

    def test_the_hold_ends_after_the_replay_wait(self, tmp_path: Path) -> None:
        """Without a replay the held rows go out once REPLAY_WAIT has passed."""
        csv = self.restarted(tmp_path, last=3)
        try:
            seq = Sequencer(csv, now=0.0)
            for msg in ticks(10, 12):
                seq.add(msg, now=0.0)
            assert seq.holding(now=REPLAY_WAIT - 0.1)
            assert not seq.holding(now=REPLAY_WAIT)
            seq.flush(now=REPLAY_WAIT)
        finally:
            csv.close()
        assert stamps(tmp_path / "log.csv")[3:] == ["1.000", "1.100", "1.200"]

    def test_replayed_rows_already_in_the_file_are_counted_not_written(self, tmp_path: Path) -> None:
        """The cache's replay of rows the file holds is skipped and counted as replayed."""
        csv = self.restarted(tmp_path, last=3)
        try:
            seq = Sequencer(csv, now=0.0)
            for msg in ticks(1, 4):
                seq.add(msg, now=0.0)
            refused = seq.flush(now=1.0, everything=True)
        finally:
            csv.close()
        assert {r.refusal for r in refused} == {Refusal.REPLAYED}
        assert seq.replayed == 3
        assert stamps(tmp_path / "log.csv") == ["0.100", "0.200", "0.300", "0.400"]
