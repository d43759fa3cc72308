"""A hostile peer: a stock Zenoh client (the eclipse-zenoh package, nothing of Flotilla's
installed) that does, in one run, everything issue 9 found breaking a fleet:

- a `Clock` saying `finished` at tick 0, a lockstep `Clock` with an old tick, a clock at
  tick u64::MAX, a clock that jumps far ahead, and garbage on the clock key;
- `VelocityCommand`s for a follower stamped with far-future ticks (1e9, u64::MAX) and a
  velocity of 1e300, a command naming another robot than its key, garbage commands;
- bad formation requests: `kx=1e300`, `beta=1e9`, empty parameter names, random bytes as payloads
  (with no encoding and with a protobuf one), and 300 seeded bad requests, each of which
  must be refused;
- liveliness tokens on `alive/recorder/x` (and, with --silent-follower ID, on that
  follower's key: a controller that is "alive" but never answers), held while it runs.

Usage: hostile_peer.py ENDPOINT FLEET [--seconds S] [--silent-follower ID]

Messages are protobuf, encoded by hand here (a few varints and doubles), as any client
could. Prints one JSON line: what it sent and how many requests were accepted (must be 0).
"""

import json
import random
import struct
import sys
import time


from fleet_session import get_options, open_session

U64_MAX = (1 << 64) - 1


def varint(n):
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def field_varint(number, value):
    return varint(number << 3) + varint(value)


def field_bytes(number, data):
    return varint((number << 3) | 2) + varint(len(data)) + data


def field_double(number, value):
    return varint((number << 3) | 1) + struct.pack("<d", value)


def duration(seconds):
    return field_varint(1, seconds) if seconds else b""


def clock(tick, *, finished=False, mode=1, total=0, run=0, epoch=0, controllers=4):
    msg = field_varint(1, tick) + field_varint(2, tick)
    msg += field_bytes(3, duration(min(tick // 100, (1 << 63) - 1)))
    msg += field_varint(4, epoch) + field_varint(5, mode)
    if finished:
        msg += field_varint(7, 1)
    msg += field_varint(8, total) + field_varint(9, run) + field_varint(11, controllers)
    return msg


def command(robot, tick, v, omega=0.0):
    velocity = field_double(1, v) + field_double(2, omega)
    msg = field_bytes(1, robot.encode()) + field_varint(2, tick) + field_varint(3, 0)
    msg += field_bytes(4, duration(1)) + field_bytes(5, velocity)
    return msg


PROTOBUF_CLOCK = "application/protobuf;flotilla.v1.Clock"
PROTOBUF_COMMAND = "application/protobuf;flotilla.v1.VelocityCommand"


def ask(session, selector, payload=None, encoding=None):
    """'ok', 'err' or 'none' for the first reply."""
    for reply in session.get(selector, **get_options(payload, encoding)):
        return "ok" if reply.ok is not None else "err"
    return "none"


def bad_requests(rng, fleet, robots):
    """300 seeded requests that must all be refused."""
    root = f"flotilla/{fleet}"
    numbers = ["1e300", "-1e300", "NaN", "inf", "-inf", "1e9", "-5", "0", "abc", "", "1e-300"]
    out = []
    for _ in range(300):
        kind = rng.randrange(8)
        robot = rng.choice(robots)
        if kind == 0:
            out.append((f"{root}/robot/{robot}/formation?kx={rng.choice(['1e300', '-1', '0', 'NaN', '1e9'])}", None, None))
        elif kind == 1:
            out.append((f"{root}/robot/{robot}/formation?beta={rng.choice(['1e9', '-1e9', 'inf', '100'])}", None, None))
        elif kind == 2:
            # Empty names beside a real one. (A selector of empty names alone, `?=;=;=`,
            # reaches the queryable as no parameters at all: Zenoh drops them in the
            # client, so the plant sees a plain read; see main.)
            out.append((f"{root}/formation?shape=line;" + ";".join(["="] * rng.randrange(1, 4)), None, None))
        elif kind == 3:
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
            enc = rng.choice([None, "application/protobuf;flotilla.v1.Formation", "zenoh/bytes", "application/json"])
            out.append((f"{root}/formation", junk, enc))
        elif kind == 4:
            out.append((f"{root}/robot/{robot}/formation?d={rng.choice(numbers)}", None, None))
        elif kind == 5:
            out.append((f"{root}/formation?shape=line;spacing={rng.choice(numbers)}", None, None))
        elif kind == 6:
            out.append((f"{root}/robot/{robot}/formation?{rng.choice(['dd', 'x', 'beta;beta', 'd=0.3;d=0.3', 'leader=ghost'])}=1", None, None))
        else:
            out.append((f"{root}/robot/ghost{rng.randrange(100)}/formation?d=0.3", None, None))
    return out


def main():
    args = sys.argv[1:]
    seconds = 4.0
    silent = None
    if "--seconds" in args:
        i = args.index("--seconds")
        seconds = float(args[i + 1])
        del args[i : i + 2]
    if "--silent-follower" in args:
        i = args.index("--silent-follower")
        silent = args[i + 1]
        del args[i : i + 2]
    endpoint, fleet = args
    root = f"flotilla/{fleet}"
    rng = random.Random(2010)
    session = open_session(endpoint)
    tokens = [session.liveliness().declare_token(f"{root}/alive/recorder/x")]
    if silent:
        tokens.append(session.liveliness().declare_token(f"{root}/alive/follower/{silent}"))
    time.sleep(0.5)
    clocks = session.declare_publisher(f"{root}/clock", encoding=PROTOBUF_CLOCK)
    cmd_f1 = session.declare_publisher(f"{root}/robot/f1/cmd", encoding=PROTOBUF_COMMAND)
    sent = {"clocks": 0, "commands": 0, "requests": 0}
    accepted = []

    deadline = time.monotonic() + seconds
    round_ = 0
    while True:
        round_ += 1
        # Clocks that lie: finished early, old lockstep ticks, u64::MAX, far jumps, garbage.
        for c in [
            clock(0, finished=True),
            clock(0, finished=True, mode=2),
            clock(1, mode=1),
            clock(U64_MAX, mode=2),
            clock(U64_MAX, finished=True, total=U64_MAX),
            clock(10**9, mode=2),
            b"\xff\xff\xff\xff",
            b"",
        ]:
            clocks.put(c)
            sent["clocks"] += 1
        # Commands from the future, huge, forged, garbage.
        for c in [
            command("f1", 10**9, 1e300),
            command("f1", U64_MAX, 1e300, -1e300),
            command("f2", 1, 1e300),
            b"\x08\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff",
        ]:
            cmd_f1.put(c)
            sent["commands"] += 1
        if round_ == 1:
            for selector, payload, encoding in [
                (f"{root}/robot/f2/formation?kx=1e300", None, None),
                (f"{root}/robot/f2/formation?beta=1e9", None, None),
                (f"{root}/formation", bytes([0x0A, 0x03, 0x66, 0x31, 0x32]), None),
                (f"{root}/formation", bytes(rng.randrange(256) for _ in range(12)), "application/protobuf;flotilla.v1.Formation"),
                (f"{root}/control/stop?x=1", None, None),
            ] + bad_requests(rng, fleet, ["f1", "f2", "f3"]):
                sent["requests"] += 1
                if ask(session, selector, payload, encoding) == "ok":
                    accepted.append(selector)
            # `?=;=;=` arrives as a plain read (Zenoh drops empty pairs before sending):
            # it must read, and the formation must not have moved.
            for reply in session.get(f"{root}/formation?=;=;=", timeout=5.0):
                if reply.ok is None or json.loads(reply.ok.payload.to_string()).get("epoch") != 0:
                    accepted.append("?=;=;= changed or failed to read the formation")
        if time.monotonic() >= deadline:
            break
        time.sleep(0.05)

    for t in tokens:
        t.undeclare()
    print(json.dumps({"sent": sent, "accepted": accepted}))
    session.close()
    sys.exit(1 if accepted else 0)


if __name__ == "__main__":
    main()
