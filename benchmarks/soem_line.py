"""The wall-time cycle the emulated EtherCAT line holds with SOEM at 1 kHz: jitter and lost frames.

``servonet run --config master/machines/ethercat_gantry.toml --drives-only --ethercat-iface B``
serves the three drives on one end of a veth pair; pysoem (SOEM) is the master on the other end,
as in ``tests/ethercat/test_soem_line.py`` (its veth and process helpers are used): scan, map,
DC with SYNC0 at 1 ms, OP, then the cyclic exchange (send, receive with a 2 ms timeout as SOEM's
default, one frame in flight) every millisecond for ``--duration`` seconds, the drives held in
OPERATION ENABLED on their positions.

Printed: cycles; frames lost (no answer within the receive timeout) and frames with another
working counter than 9; the master's cycle jitter (|send period - 1 ms|: p50, p99, max) and the
round trip (send to the answer: p50, p99, max), as SOEM's process measured them; and the line's
own turn-around (kernel receive time to send, from its status lines). Needs root (veth, raw
sockets); the master runs at nice -10, the priority the line takes. The numbers belong to the host: the master is a Python loop and the line a Python
process, on the same shared machine.

    sudo .venv/bin/python -m benchmarks.soem_line --duration 60
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import struct
import sys
import time
from pathlib import Path

import pysoem

_kit_path = Path(__file__).resolve().parents[1] / "tests" / "ethercat" / "soem_kit.py"
_spec = importlib.util.spec_from_file_location("soem_kit", _kit_path)
assert _spec is not None and _spec.loader is not None
soem_kit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(soem_kit)

CYCLE_S = 0.001
EXPECTED_WKC = 9
SPIN_S = 0.0003
RXPDO = struct.Struct("<Hih")
TXPDO = struct.Struct("<Hih")


def percentiles(values: list[float]) -> str:
    if not values:
        return "-"
    v = sorted(values)

    def at(q: float) -> float:
        return v[min(len(v) - 1, int(q * len(v)))]

    return f"p50 {at(0.5) * 1e6:.0f} us, p99 {at(0.99) * 1e6:.0f} us, max {v[-1] * 1e6:.0f} us"


def wait_until(t: float) -> None:
    """Sleep to shortly before ``t``, then spin (the benchmark's master loop, not product code)."""
    rest = t - time.perf_counter() - SPIN_S
    if rest > 0:
        time.sleep(rest)
    while time.perf_counter() < t:
        pass


def bring_up(m: pysoem.Master, receive_timeout_us: int) -> None:
    for _ in range(5):
        if m.config_init() == 3 and all(s.id == 0x402 for s in m.slaves):
            break
    else:
        raise SystemExit("config_init did not find the three drives")
    if m.config_map() != 48:
        raise SystemExit("config_map: not the 48-byte image")
    m.config_dc()
    for s in m.slaves:
        s.dc_sync(True, 1_000_000)
        s.sdo_write(0x6060, 0, struct.pack("<b", 8))
        s.output = RXPDO.pack(0, 0, 0)
    m.state = pysoem.OP_STATE
    m.write_state()
    deadline = time.monotonic() + 60
    while m.read_state() != pysoem.OP_STATE:
        if time.monotonic() > deadline:
            raise SystemExit("the slaves did not reach OP")
        m.send_processdata()
        m.receive_processdata(receive_timeout_us)
        time.sleep(CYCLE_S)
    while True:  # the positions from a frame that came back whole
        m.send_processdata()
        if m.receive_processdata(receive_timeout_us) == EXPECTED_WKC:
            break
        time.sleep(CYCLE_S)
    holds = [TXPDO.unpack(bytes(s.input))[1] for s in m.slaves]
    for cw in (0x06, 0x07, 0x0F):  # CiA 402: enable each drive on its position
        for _ in range(200):
            for s, hold in zip(m.slaves, holds, strict=True):
                s.output = RXPDO.pack(cw, hold, 0)
            m.send_processdata()
            m.receive_processdata(receive_timeout_us)
            time.sleep(CYCLE_S)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of 1 kHz cycles (default 60)")
    ap.add_argument("--receive-timeout-us", type=int, default=2000,
                    help="SOEM's receive_processdata timeout (default 2000, SOEM's own)")
    args = ap.parse_args()
    why = soem_kit.can_make_veth()
    if why is not None:
        raise SystemExit(f"benchmarks.soem_line: {why}")
    try:  # the master takes the priority the line takes (a real-time master would take more)
        os.setpriority(os.PRIO_PROCESS, 0, -10)
    except OSError:
        pass
    load_before = f"{os.getloadavg()[0]:.1f}"
    veth = soem_kit.VethPair("b")
    line = soem_kit.LineProcess(veth.line_end)
    try:
        line.wait_ready()
        soem_kit.generous_soem_timeouts()  # for the start-up; the cycle uses --receive-timeout-us
        m = pysoem.Master()
        m.open(veth.master_end)
        bring_up(m, 50_000)
        n = 0
        sends: list[float] = []
        trips: list[float] = []
        lost = wrong = 0
        t = time.perf_counter() + CYCLE_S
        end = t + args.duration
        while t < end:
            n += 1
            wait_until(t)
            t0 = time.perf_counter()
            sends.append(t0)
            m.send_processdata()
            wkc = m.receive_processdata(args.receive_timeout_us)
            t1 = time.perf_counter()
            if wkc <= 0:
                lost += 1
            else:
                trips.append(t1 - t0)
                if wkc != EXPECTED_WKC:
                    wrong += 1
            t += CYCLE_S
            if t < time.perf_counter() - 10 * CYCLE_S:  # the master itself stalled: no burst
                t = time.perf_counter() + CYCLE_S
        m.read_state()
        states = [hex(s.state) for s in m.slaves]
        pds = [hex(TXPDO.unpack(bytes(s.input))[0]) for s in m.slaves]
        m.state = pysoem.INIT_STATE
        m.write_state()
        m.close()
    finally:
        code = line.stop()
        veth.close()
    jitter = [abs(b - a - CYCLE_S) for a, b in zip(sends, sends[1:], strict=False)]
    turn = [ln for ln in line.lines if "turn-around" in ln]
    print(f"cycles {n} at 1 kHz over {args.duration:.0f} s of wall time, receive timeout {args.receive_timeout_us} us, "
          f"load average before {load_before}, after {os.getloadavg()[0]:.1f}")
    print(f"frames lost {lost} ({100 * lost / max(1, n):.3f} %), wrong working counter {wrong}")
    print(f"master cycle jitter |period - 1 ms|: {percentiles(jitter)}")
    print(f"round trip (send -> answer): {percentiles(trips)}")
    print(f"slave states at the end: {states}, statuswords {pds}; line exit code {code}")
    status = [ln for ln in line.lines if "frames " in ln]
    if status:
        print(f"line's last status: {status[-1].split('servonet.ethercat: ')[-1]}")
    worst = [float(x) for ln in turn for x in re.findall(r"max (\d+) us", ln)]
    if worst:
        p99 = [float(x) for ln in turn for x in re.findall(r"p99 (\d+) us", ln)]
        print(f"line turn-around per second: worst p99 {max(p99):.0f} us, worst max {max(worst):.0f} us")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
