"""Chaos scenarios for the link's second safety pass, against a real slave process on loopback:
plaintext on a wildcard address, a Step and a protocol violation in one write (the wedge), the
emergency stop under monitor and admin floods, re-referencing a drive during a master outage,
and model uploads that try to leave the store or carry a hostile model. Each returns its
figures; `tests/test_chaos_safety.py` runs them small, `rcs bench chaos` at full size."""

from __future__ import annotations

import asyncio
import json
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from protocol import ClientSession, encode_frame
from protocol import messages as m
from tools.chaos.harness import Harness, wait_until
from tools.chaos.models import constant_model
from tools.chaos.scenarios import LINK_TIMEOUT_S, _slave_sets, flood_status
from tools.client import AdminLink, Target, monitor_call
from tools.procs import event_time, set_args

VIOLATIONS = ("second_step", "garbage", "pipelined")


def _safety_slave(h: Harness, workdir: Path) -> tuple[int, str]:
    """A slave with an admin socket and a model store; returns (port, socket path)."""
    sock = workdir / "slave.sock"
    store = workdir / "store"
    _slave, port = h.slave(
        _slave_sets(
            f'link.admin_socket="{sock}"',
            f'compensation.store_dir="{store}"',
            time_scale=20.0,
        )
    )
    return port, str(sock)


def _status(port: int = 0, sock: str | None = None) -> dict[str, Any]:
    _, reply = asyncio.run(
        monitor_call("127.0.0.1", port, m.StatusRequest(), m.Status, unix_path=sock, timeout_s=5.0)
    )
    assert isinstance(reply, m.Status)
    return reply.model_dump()


# -- plaintext on a wildcard address ------------------------------------------------------------
def plaintext_wildcard(workdir: Path, hosts: tuple[str, ...] = ("", "0.0.0.0")) -> dict[str, Any]:
    """`rcs-slave` with plaintext on the empty host / 0.0.0.0: it must refuse to start, in one
    line, before listening (nothing is ever sent to a non-loopback address)."""
    workdir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"hosts": list(hosts), "refused": 0, "lines": [], "started": 0}
    for host in hosts:
        ready = workdir / f"wild-{len(out['lines'])}.port"
        sets = [s for s in _slave_sets() if not s.startswith("link.host=")]
        sets.append(f'link.host="{host}"')
        argv = [sys.executable, "-m", "slave_daemon", "--ready-file", str(ready)]
        done = subprocess.run(
            [*argv, *set_args(sets)], capture_output=True, text=True, timeout=60.0
        )
        said = [ln for ln in done.stderr.splitlines() if ln.startswith("rcs-slave:")]
        out["lines"].append(said[0] if said else "")
        out["started"] += ready.exists()
        one_line = len(said) == 1 and "refusing plaintext" in said[0]
        out["refused"] += done.returncode == 1 and one_line
    return out


# -- the wedge: a Step and a violation in one write ---------------------------------------------
async def _violate(port: int, violation: str, session_id: int, at_mm: float) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        st = m.Step(
            axis=m.Axis.TRANSLATION, delta_mu=0.5, target_mu=at_mm + 0.5, master_v_mu_s=10.0
        )
        if violation == "pipelined":  # Hello, Step, Step in one write, before the HelloAck
            data = encode_frame(m.Hello(software="chaos"), session_id=session_id)
            data += encode_frame(st, session_id=session_id, seq=1)
            writer.write(data + encode_frame(st, session_id=session_id, seq=2))
        else:
            session = ClientSession(session_id, software="chaos")
            writer.write(session.connect())
            while not any(
                isinstance(e.message, m.HelloAck)
                for e in session.receive_data(await asyncio.wait_for(reader.read(65536), 5.0))
            ):
                pass
            nonce = session.nonce
            assert nonce is not None
            data = encode_frame(st, session_id=nonce, seq=1)
            if violation == "second_step":  # a second Step at window 1
                data += encode_frame(st, session_id=nonce, seq=2)
            else:
                data += b"GARBAGE!"
            writer.write(data)
        while await asyncio.wait_for(reader.read(65536), 5.0):
            pass  # until the slave closes it
    finally:
        writer.close()


def _wedge_on(port: int, sock: str, violations: tuple[str, ...], rounds: int) -> dict[str, Any]:
    rng = random.Random(7)
    wedged = 0
    recover_s: list[float] = []
    done_before = _status(sock=sock)["steps_done"]
    tries = 0
    for _ in range(rounds):
        for violation in violations:
            tries += 1
            t0 = time.monotonic()
            at_mm = _status(sock=sock)["translation_mm"]
            asyncio.run(_violate(port, violation, rng.getrandbits(32) or 1, at_mm))
            try:
                wait_until(lambda: _status(sock=sock)["state"] != "busy", 10.0, "not busy")
            except Exception:
                wedged += 1
                continue

            # a fresh master is admitted (after the violator's session lapsed)
            asyncio.run(monitor_call("127.0.0.1", port, None, None, role=m.Role.MASTER))
            recover_s.append(time.monotonic() - t0)
    st = _status(sock=sock)
    return {
        "violations": list(violations),
        "tries": tries,
        "wedged": wedged,
        "recovered_worst_s": max(recover_s) if recover_s else float("inf"),
        "steps_executed": st["steps_done"] - done_before,
        "state_after": st["state"],
    }


def wedge(workdir: Path, *, rounds: int = 1) -> dict[str, Any]:
    """Each violation right after a Step, in one write: never a wedged slave (the step before
    it runs or is failed, then a new master is admitted)."""
    with Harness(workdir) as h:
        port, sock = _safety_slave(h, workdir)
        return _wedge_on(port, sock, VIOLATIONS, rounds)


# -- the emergency stop under floods -------------------------------------------------------------
async def _estop_on(port: int, sock: str, monitors: int, admins: int, stops: int) -> dict[str, Any]:
    stop_flag = [False]
    counts = {"sent": 0, "answered": 0, "cut": 0}

    idle = []
    for i in range(admins):  # idle admin connections holding the admin socket's slots
        reader, writer = await asyncio.open_unix_connection(sock)
        session = ClientSession(0x8000 + i, role=m.Role.ADMIN)
        writer.write(session.connect())
        await asyncio.wait_for(reader.read(65536), 5.0)
        idle.append(writer)
    tasks = [asyncio.create_task(flood_status(port, stop_flag, counts)) for _ in range(monitors)]
    await asyncio.sleep(0.3)  # the flood is on
    sent_at: list[float] = []
    answered = resets = statuses = 0
    for _ in range(stops):
        sent_at.append(time.time())
        await monitor_call("", 0, m.Stop(reason="chaos e-stop"), None, unix_path=sock)
        answered += 1
        _, ack = await monitor_call("", 0, m.Reset(), m.ResetAck, unix_path=sock)
        resets += isinstance(ack, m.ResetAck)
        _, st = await monitor_call("", 0, m.StatusRequest(), m.Status, unix_path=sock)
        statuses += isinstance(st, m.Status)
        await asyncio.sleep(0.05)
    stop_flag[0] = True
    await asyncio.gather(*tasks, return_exceptions=True)
    for w in idle:
        w.close()
    return {
        "monitors": monitors,
        "idle_admins": admins,
        "stops": stops,
        "stops_answered": answered,
        "resets_answered": resets,
        "statuses_answered": statuses,
        "flood_requests": counts["sent"],
        "sent_at": sent_at,
    }


def estop_flood(
    workdir: Path, *, monitors: int = 4, admins: int = 4, stops: int = 20
) -> dict[str, Any]:
    """`rcs stop` / `rcs reset` / `rcs status` over the admin socket while `monitors` monitors
    flood StatusRequest and `admins` idle admin connections hold slots; the stop latency is
    from the request to the slave's `stop_requested` (its own log's clock)."""
    with Harness(workdir) as h:
        port, sock = _safety_slave(h, workdir)
        r = asyncio.run(_estop_on(port, sock, monitors, admins, stops))
        slave = h.processes[0]
        wait_until(
            lambda: sum(e.get("event") == "stop_requested" for e in slave.events()) >= stops,
            10.0,
            "the slave's stops",
        )
        seen = [event_time(e) for e in slave.events() if e.get("event") == "stop_requested"]
        lat = sorted(s - t for s, t in zip(seen, r.pop("sent_at"), strict=False))
        r["stop_latency_ms_p50"] = 1e3 * lat[len(lat) // 2] if lat else float("inf")
        r["stop_latency_ms_max"] = 1e3 * lat[-1] if lat else float("inf")
        return r


# -- zero during a master outage ---------------------------------------------------------------
async def _zero_outage_on(port: int, sock: str, tries: int) -> dict[str, Any]:
    refused = 0
    details: list[str] = []
    for i in range(tries):
        session = ClientSession(0x9000 + i, software="chaos master")
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(session.connect())
        hello = None
        while hello is None:
            for ev in session.receive_data(await asyncio.wait_for(reader.read(65536), 10.0)):
                if isinstance(ev.message, m.HelloAck):
                    hello = ev.message
        writer.transport.abort()  # the link goes down (no FIN): the session may resume
        await asyncio.sleep(0.05)
        async with AdminLink(Target("127.0.0.1", port, unix_path=sock)) as admin:
            ack = await admin.drive(m.Axis.TRANSLATION, m.DriveAction.ZERO, 0.0)
        refused += not ack.ok and "master session is live" in ack.detail
        details.append(ack.detail)
        await asyncio.sleep(LINK_TIMEOUT_S)  # let it lapse before the next try
    return {"tries": tries, "refused": refused, "detail": details[-1] if details else ""}


def zero_outage(workdir: Path, *, tries: int = 5) -> dict[str, Any]:
    """`rcs zero` right after a master's link went down (its session still live): refused."""
    with Harness(workdir) as h:
        port, sock = _safety_slave(h, workdir)
        return asyncio.run(_zero_outage_on(port, sock, tries))


# -- upload traversal and a hostile model ------------------------------------------------------
async def _upload_on(port: int, sock: str, store: Path) -> dict[str, Any]:
    data, model_id = constant_model()
    marker = f"rcs-chaos-escape-{random.Random(3).getrandbits(24):06x}"
    absolute = Path(tempfile.gettempdir()) / marker
    ids = [f"../{marker}", f"../../{marker}", str(absolute), f"{model_id}/../../{marker}"]
    refused = 0
    async with AdminLink(Target("127.0.0.1", port, unix_path=sock)) as admin:
        for bad in ids:
            ack = await admin.upload(data, bad, {"label": "chaos traversal"})
            refused += not ack.ok and "not a model id" in ack.detail
        hostile = await admin.upload(data, model_id, {"label": "chaos hostile"})
    roots = {store.parent, store.parent.parent, Path(tempfile.gettempdir())}
    escaped = sum(1 for root in roots for p in root.glob(f"{marker}*"))
    stored = sorted(p.name for p in (store / "models").glob("*")) if store.exists() else []
    return {
        "traversal_ids": len(ids),
        "traversal_refused": refused,
        "files_outside_store": escaped,
        "hostile_stored": bool(hostile.stored),
        "hostile_detail": hostile.detail,
        "store_files": stored,
    }


def upload_attacks(workdir: Path) -> dict[str, Any]:
    """Uploads whose id is a path (relative, absolute, hidden behind a valid id) and a valid
    artefact with a hostile model: all refused, nothing written anywhere."""
    with Harness(workdir) as h:
        port, sock = _safety_slave(h, workdir)
        return asyncio.run(_upload_on(port, sock, workdir / "store"))


def link_attacks_small(workdir: Path) -> dict[str, Any]:
    """The suite's small run: the wedge, the e-stop under floods, zero during an outage and the
    upload attacks against one slave process (each slave start costs a second or two)."""
    with Harness(workdir) as h:
        port, sock = _safety_slave(h, workdir)
        out: dict[str, Any] = {"wedge": _wedge_on(port, sock, VIOLATIONS, 1)}
        out["upload"] = asyncio.run(_upload_on(port, sock, workdir / "store"))
        out["estop"] = asyncio.run(_estop_on(port, sock, 4, 4, 2))
        out["estop"].pop("sent_at")
        out["zero"] = asyncio.run(_zero_outage_on(port, sock, 1))
        out["status"] = {k: v for k, v in _status(sock=sock).items() if k != "extra_json"}
        out["link"] = json.loads(_status(sock=sock)["extra_json"]).get("link", {})
        return out
