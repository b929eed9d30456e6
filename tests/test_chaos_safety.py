"""The link's second safety pass, attacked through a real slave process (marker `chaos`): a
Step and each protocol violation in one write, model uploads whose id is a path or whose model
is hostile, the e-stop under monitor and admin floods, zero during a master outage. Small here
(one slave process); at full size, with the plaintext-on-a-wildcard scenario and the timing
figures, in `rcs bench chaos`."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.chaos.safety import link_attacks_small

pytestmark = [pytest.mark.chaos, pytest.mark.timeout(120)]


def test_wedge_upload_estop_and_zero_attacks_on_one_slave(tmp_path: Path) -> None:
    r = link_attacks_small(tmp_path)
    wedge = r["wedge"]
    assert wedge["tries"] == 3 and wedge["wedged"] == 0, wedge
    assert wedge["steps_executed"] == 3  # the step before each violation ran, once
    up = r["upload"]
    assert up["traversal_refused"] == up["traversal_ids"] == 4, up
    assert up["files_outside_store"] == 0 and not up["hostile_stored"], up
    assert "validation inputs" in up["hostile_detail"] and up["store_files"] == []
    stop = r["estop"]
    assert stop["stops_answered"] == stop["resets_answered"] == stop["statuses_answered"] == 2
    assert stop["flood_requests"] > 0
    assert r["zero"]["refused"] == r["zero"]["tries"] == 1, r["zero"]
    assert r["status"]["state"] == "ready" and r["link"]["watchdog_failed"] == 0
