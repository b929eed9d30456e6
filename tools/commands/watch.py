"""`rcs watch`: a live terminal view of both daemons (both axes' positions and following
errors, each axis's model and its compensation warning, the last steps and their errors,
combined-step counts, round trip, tracking lag, force, clamp, clutch, battery, faults with
hints, link state),
redrawn in place. Plain terminal output (works over SSH, no mouse); `q` or Ctrl-C quits. Each
daemon is polled over one persistent monitor connection, far below the slave's status rate
limit; a daemon that does not answer gets a red line and is retried."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Iterator

from tools.client import ClientError, MonitorClient, Target, add_target_options, args_target
from tools.watch.view import Seen, frame

#: slowest poll while a daemon is unreachable (each attempt waits up to the timeout)
RETRY_MAX_S = 2.0
#: how long a poll waits for a daemon to connect or answer
POLL_TIMEOUT_S = 2.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("watch", help="live view of the slave and the master (q or Ctrl-C quits)")
    add_target_options(p, "slave", prefix="slave-")
    add_target_options(p, "master", prefix="master-")
    p.add_argument(
        "--interval-s",
        type=float,
        default=0.2,
        help="time between polls of each daemon, s (at least 0.05)",
    )
    p.add_argument(
        "--once",
        action="store_true",
        help="print one frame and exit: 0 if both daemons answered, else 1",
    )
    p.set_defaults(func=_watch)


def _watch(args: argparse.Namespace) -> int:
    if not 0.05 <= args.interval_s <= 60:
        print("rcs watch: --interval-s must be between 0.05 and 60", file=sys.stderr)
        return 2
    try:
        slave = args_target(args, "slave", prefix="slave-", timeout_s=POLL_TIMEOUT_S)
        master = args_target(args, "master", prefix="master-", timeout_s=POLL_TIMEOUT_S)
    except ClientError as exc:
        print(f"rcs watch: {exc}", file=sys.stderr)
        return 1
    if args.once:
        return asyncio.run(_once(slave, master, args.interval_s))
    return asyncio.run(_live(slave, master, args.interval_s))


async def _poll(client: MonitorClient, seen: Seen) -> bool:
    try:
        seen.update(await client.status())
        return True
    except ClientError as exc:
        seen.fail(str(exc))
        return False


async def _once(slave: Target, master: Target, interval_s: float) -> int:
    from rich.console import Console

    clients = [MonitorClient(t) for t in (slave, master)]
    seen = [Seen(t.where) for t in (slave, master)]
    try:
        ok = await asyncio.gather(*(_poll(c, s) for c, s in zip(clients, seen, strict=True)))
    finally:
        for c in clients:
            await c.close()
    Console().print(frame(seen[0], seen[1], interval_s, live=False))
    return 0 if all(ok) else 1


async def _poller(
    client: MonitorClient, seen: Seen, interval_s: float, changed: asyncio.Event
) -> None:
    wait_s = interval_s
    loop = asyncio.get_running_loop()
    while True:
        t0 = loop.time()
        ok = await _poll(client, seen)
        changed.set()
        wait_s = interval_s if ok else min(RETRY_MAX_S, max(interval_s, wait_s * 2))
        await asyncio.sleep(max(0.0, wait_s - (loop.time() - t0)))


@contextlib.contextmanager
def _keys(quit_: asyncio.Event) -> Iterator[None]:
    """`q` quits: the terminal in cbreak mode (keys one by one, Ctrl-C still a signal),
    restored on the way out. No terminal on stdin: Ctrl-C (or SIGTERM) only."""
    loop = asyncio.get_running_loop()
    fd = sys.stdin.fileno() if sys.stdin is not None else -1
    if fd < 0 or not sys.stdin.isatty():
        yield
        return
    import termios
    import tty

    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)

    def on_key() -> None:
        with contextlib.suppress(OSError):
            if sys.stdin.read(1) in ("q", "Q"):
                quit_.set()

    loop.add_reader(fd, on_key)
    try:
        yield
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


async def _live(slave: Target, master: Target, interval_s: float) -> int:
    from rich.console import Console
    from rich.live import Live

    loop = asyncio.get_running_loop()
    quit_, changed = asyncio.Event(), asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, quit_.set)
    clients = [MonitorClient(t) for t in (slave, master)]
    seen = [Seen(t.where) for t in (slave, master)]
    pollers = [
        asyncio.create_task(_poller(c, s, interval_s, changed))
        for c, s in zip(clients, seen, strict=True)
    ]
    console = Console()
    try:
        with (
            _keys(quit_),
            Live(
                frame(seen[0], seen[1], interval_s, live=True),
                console=console,
                screen=True,
                auto_refresh=False,
            ) as live,
        ):
            while not quit_.is_set():
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(interval_s):
                        await quit_.wait()
                changed.clear()
                live.update(frame(seen[0], seen[1], interval_s, live=True), refresh=True)
    finally:
        for task in pollers:
            task.cancel()
        await asyncio.gather(*pollers, return_exceptions=True)
        for c in clients:
            await c.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    return 0
