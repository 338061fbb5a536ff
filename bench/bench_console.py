"""Console load benchmark: server CPU per session, how many sessions hold real time, and
the time from an operator's action to the scene showing it.

    python bench/bench_console.py [--workers 2] [--sessions 1,8,16,24,32,40,48] [--measure 8]

The console runs as `auv-console --workers N` does: the front (console/front.py) on a
thread of this process and N worker processes (`--workers 0`: one ConsoleServer in this
process and no front, the layout before workers). Its CPU is the sum over all of them. The
raw websocket clients (bench/viser_ws_client.py, one per session, as browsers would be)
run in a child process so that decoding their frames is not counted. For each number of
concurrent sessions N, after a warm-up, over `--measure` seconds:

- real-time factor of every session: its sim seconds per wall second (target speed 1);
- scene rate seen by every client: pose updates of the AUV per second;
- action latency: each client moves the r_safe slider once a second and times until the
  redrawn path around the diver arrives (what a browser shows after the move);
- server CPU: CPU seconds per wall second over the front and every worker (1.0 = one
  core), of which the front's (column "front": relaying every frame), and per session
  (above the idle server); memory (resident, MB, summed).

N "holds" when every session keeps a real-time factor >= 0.99, every client gets >= 25
scene updates per second and the p95 action -> scene latency is under 100 ms. Bounded:
about 15 s per N. The machine's load average is printed: others' work shows up there.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import console_servers  # noqa: E402

RTF_MIN = 0.99
SCENE_HZ_MIN = 25.0
P95_MAX_MS = 100.0
WARMUP_S = 4.0
CLOSE_MARGIN_S = 2.0  # clients stay this long after their window: the server's ends first
PATH_NODE = "/diver_hat/path"
LOAD0 = " ".join(f"{x:.1f}" for x in os.getloadavg())
R_SAFE_LABEL = "r_safe [m]"


# -- the client side (child process) ---------------------------------------------------


async def run_clients(url: str, n: int, warmup_s: float, measure_s: float) -> dict:
    """Connect n raw clients, wait, measure; return per-client rates and latencies."""
    from viser_ws_client import connect

    clients = [await connect(url) for _ in range(n)]
    await asyncio.gather(*(c.wait_for(lambda c: "/auv" in c.poses, 60.0) for c in clients))
    uuids = [c.gui_uuid(R_SAFE_LABEL) for c in clients]
    print("READY", flush=True)
    start = time.monotonic() + warmup_s
    results = await asyncio.gather(
        *(
            measure(c, uuid, i, start, measure_s)
            for i, (c, uuid) in enumerate(zip(clients, uuids, strict=True))
        )
    )
    await asyncio.gather(*(c.receive_for(CLOSE_MARGIN_S) for c in clients))
    for c in clients:
        await c.close()
    return {"scene_hz": [r[0] for r in results], "latency_s": [x for r in results for x in r[1]]}


async def measure(client, r_safe_uuid: str, index: int, start: float, seconds: float):
    """(AUV pose updates per second, action latencies) of one client over the window."""
    await receive_until(client, start)
    end = start + seconds
    poses, latencies = 0, []
    next_probe = start + (index % 10) / 10  # spread the clients' probes over each second
    value, pending, sent = 5.0, None, 0.0
    while (now := time.monotonic()) < end:
        if pending is None and now >= next_probe:
            value = 11.0 - value  # 5 m <-> 6 m
            await client.send_gui_value(r_safe_uuid, value)
            pending, sent, next_probe = value, now, next_probe + 1.0
        wait = end - now if pending is not None else min(end, next_probe) - now
        for message in await client.receive_one(max(wait, 0.0)):
            if message["type"] == "SetPositionMessage" and message["name"] == "/auv":
                poses += 1
            elif pending is not None and shows_radius(message, pending):
                latencies.append(time.monotonic() - sent)
                pending = None
    return poses / seconds, latencies


def shows_radius(message: dict, r: float) -> bool:
    if message["type"] != "SceneNodeUpdateMessage" or message["name"] != PATH_NODE:
        return False
    scale = message["updates"].get("scale")
    return scale is not None and abs(scale[0] - r) < 1e-9


async def receive_until(client, deadline: float) -> None:
    while (left := deadline - time.monotonic()) > 0:
        await client.receive_one(left)


# -- the server side (this process) -----------------------------------------------------


def run_load(server, n: int, measure_s: float) -> dict:
    """Serve n clients from a child process; measure the server while they watch."""
    url = f"ws://127.0.0.1:{server.port}"
    child = console_servers.clients_ready(__file__, url, str(n), str(WARMUP_S), str(measure_s))
    time.sleep(WARMUP_S)
    spread = server.per_worker()
    wall0, (cpu0, sim0), front0 = time.monotonic(), server.snapshot(), server.front_cpu_s()
    time.sleep(measure_s)
    wall1, (cpu1, sim1), front1 = time.monotonic(), server.snapshot(), server.front_cpu_s()
    rss = server.rss_mb()
    rtf = [(sim1[sid] - sim0[sid]) / (wall1 - wall0) for sid in sim0 if sid in sim1]
    clients = json.loads(child.stdout.read().strip().splitlines()[-1])
    child.wait(timeout=60)
    wait_for(lambda: len(server.snapshot()[1]) == 0)
    return {
        "n": n,
        "cpu": (cpu1 - cpu0) / (wall1 - wall0),
        "front_cpu": (front1 - front0) / (wall1 - wall0),
        "rtf": rtf,
        "scene_hz": clients["scene_hz"],
        "latency_s": clients["latency_s"],
        "rss_mb": rss,
        "spread": spread,
    }


def wait_for(predicate, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.05)


def idle_cpu(server, seconds: float = 2.0) -> float:
    wall0, cpu0 = time.monotonic(), server.snapshot()[0]
    time.sleep(seconds)
    return (server.snapshot()[0] - cpu0) / (time.monotonic() - wall0)


def holds(row: dict) -> bool:
    lat = row["latency_s"]
    return (
        len(row["rtf"]) == row["n"]
        and min(row["rtf"]) >= RTF_MIN
        and min(row["scene_hz"]) >= SCENE_HZ_MIN
        and bool(lat)
        and 1000 * float(np.percentile(lat, 95)) < P95_MAX_MS
    )


def print_table(rows: list[dict], idle: float, idle_rss: float) -> None:
    print(f"\nidle server: CPU {100 * idle:.1f} % of one core, memory {idle_rss:.0f} MB")
    header = (
        f"{'sessions':>8} {'CPU %core':>9} {'front':>6} {'CPU/session':>11} {'RTF min':>8} "
        f"{'RTF med':>8} {'scene Hz min':>12} {'scene Hz med':>12} {'p50 ms':>7} {'p95 ms':>7} "
        f"{'MB':>5} {'holds':>6}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        lat = np.array(r["latency_s"]) * 1000 if r["latency_s"] else np.array([np.nan])
        per_session = 100 * (r["cpu"] - idle) / r["n"]
        print(
            f"{r['n']:>8} {100 * r['cpu']:>9.1f} {100 * r['front_cpu']:>6.1f} "
            f"{per_session:>10.2f}% "
            f"{min(r['rtf']):>8.3f} {np.median(r['rtf']):>8.3f} "
            f"{min(r['scene_hz']):>12.1f} {np.median(r['scene_hz']):>12.1f} "
            f"{np.percentile(lat, 50):>7.0f} {np.percentile(lat, 95):>7.0f} "
            f"{r['rss_mb']:>5.0f} {'yes' if holds(r) else 'no':>6}"
        )
    best = max((r["n"] for r in rows if holds(r)), default=0)
    print(
        f"\nmost concurrent sessions holding real time (RTF >= {RTF_MIN}, scene >= "
        f"{SCENE_HZ_MIN:g} Hz, p95 action -> scene < {P95_MAX_MS:g} ms): {best}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", default="1,8,16,24,32,40,48")
    parser.add_argument("--measure", type=float, default=8.0, help="seconds measured per N")
    console_servers.add_workers_option(parser)
    parser.add_argument("--client", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.client:
        url, n, warmup, measure_s = args.client
        print(json.dumps(asyncio.run(run_clients(url, int(n), float(warmup), float(measure_s)))))
        return
    counts = [int(x) for x in args.sessions.split(",")]
    cap = max(counts)
    began = time.monotonic()
    server = console_servers.start(cap, args.workers)
    try:
        idle, idle_rss = idle_cpu(server), server.rss_mb()
        rows = []
        for n in counts:
            rows.append(run_load(server, n, args.measure))
            print(
                f"measured {n} sessions (per worker {rows[-1]['spread']}; "
                f"{time.monotonic() - began:.0f} s so far)",
                flush=True,
            )
    finally:
        server.stop()
    print(
        f"\nworkers: {args.workers or 'none (in-process server)'}; load average before: "
        f"{LOAD0}; took {time.monotonic() - began:.0f} s"
    )
    print_table(rows, idle, idle_rss)


if __name__ == "__main__":
    main()
