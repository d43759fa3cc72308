"""A stock Zenoh client (the eclipse-zenoh package, nothing of Flotilla's installed)
reading and changing a running fleet's formation through key expressions.

Usage: formation_client.py [--client] [--pki DIR] ENDPOINT FLEET

--client joins as a Zenoh client (as a host tool reaches a compose fleet through its
published port); otherwise as a peer listening on loopback only. --pki DIR speaks mutual
TLS with the operator's files from DIR (a PKI folder or the operator's bundle).

Exits non-zero with a message on the first check that fails; on success prints one JSON
line with the tick from which the final formation applies.
"""

import json
import sys
import time


from fleet_session import get_options, open_session


def get(session, selector, payload=None, encoding=None):
    """(ok, text) of the first reply; retried while there is no reply at all."""
    for _ in range(100):
        for reply in session.get(selector, **get_options(payload, encoding)):
            if reply.ok is not None:
                return True, reply.ok.payload.to_string()
            return False, reply.err.payload.to_string()
        time.sleep(0.05)
    fail(f"no reply to {selector}")


def change(session, selector, formation_key):
    """(ok, text) of a formation change, as `get`. A change whose reply was lost in transit
    is asked again, and the fleet then says it already has these settings: it does, and the
    formation it reads back is the answer (said on stderr)."""
    asked = False
    for _ in range(100):
        for reply in session.get(selector, **get_options()):
            if reply.ok is not None:
                return True, reply.ok.payload.to_string()
            text = reply.err.payload.to_string()
            if asked and "already has these settings" in text:
                print(f"no reply to the first {selector}; asked again: {text}", file=sys.stderr)
                return get(session, formation_key)
            return False, text
        asked = True
        time.sleep(0.05)
    fail(f"no reply to {selector}")


def fail(message):
    print(f"FAIL: {message}", file=sys.stderr)
    sys.exit(1)


def check(condition, message):
    if not condition:
        fail(message)


def main():
    args = sys.argv[1:]
    client = "--client" in args
    args = [a for a in args if a != "--client"]
    pki = None
    if "--pki" in args:
        i = args.index("--pki")
        pki = args[i + 1]
        del args[i:i + 2]
    endpoint, fleet = args
    root = f"flotilla/{fleet}"
    session = open_session(endpoint, client, pki=pki)

    ok, text = get(session, f"{root}/formation")
    check(ok, f"read failed: {text}")
    formation = json.loads(text)
    check([f["id"] for f in formation["followers"]] == ["f1", "f2", "f3"], f"followers: {text}")
    check(abs(formation["followers"][0]["bearing_deg"] - 45.0) < 1e-9, f"the paper's square: {text}")
    epoch = formation["epoch"]

    def refused(selector, expected, payload=None, encoding=None):
        ok, text = get(session, selector, payload, encoding)
        check(not ok, f"{selector} was accepted: {text}")
        check(expected in text, f"{selector}: error `{text}` does not say `{expected}`")
        ok, now = get(session, f"{root}/formation")
        check(ok and json.loads(now)["epoch"] == epoch, f"{selector} changed the formation: {now}")

    refused(f"{root}/formation?shape=blob;spacing=0.3", "unknown shape `blob`")
    refused(f"{root}/formation?shape=line", "spacing")
    refused(f"{root}/formation?shape=line;spacing=-1", "spacing")
    refused(f"{root}/robot/f2/formation?d=NaN", "must be finite")
    refused(f"{root}/robot/f2/formation?d=abc", "not a number")
    refused(f"{root}/robot/f2/formation?d=50", "outside")
    refused(f"{root}/robot/ghost/formation?d=0.3", "unknown robot `ghost`")
    refused(f"{root}/robot/f1/formation?leader=f1", "follows itself")
    refused(f"{root}/robot/f1/formation?colour=red", "unknown parameter `colour`")
    cycle = json.dumps({"followers": [{"id": "f1", "leader": "f2"}, {"id": "f2", "leader": "f1"}]})
    refused(f"{root}/formation", "cycle", payload=cycle, encoding="application/json")
    refused(f"{root}/formation", "payload", payload="{not json", encoding="application/json")

    ok, text = change(session, f"{root}/robot/f2/formation?d=0.25;beta=0.7", f"{root}/formation")
    check(ok, f"follower change refused: {text}")
    f2 = json.loads(get(session, f"{root}/robot/f2/formation")[1])
    check(abs(f2["distance"] - 0.25) < 1e-12 and abs(f2["bearing"] - 0.7) < 1e-12, f"f2 now: {f2}")
    # Keep the two changes well apart in ticks, so the test can tell them apart.
    time.sleep(0.5)

    ok, text = change(session, f"{root}/formation?shape=line;spacing=0.3", f"{root}/formation")
    check(ok, f"shape change refused: {text}")
    after = json.loads(text)
    check(after["epoch"] == epoch + 2, f"epoch after two changes: {text}")
    epoch = after["epoch"]
    refused(f"{root}/formation?shape=wedge;spacing=0", "spacing")
    print(json.dumps({"effective_tick": after["effective_tick"], "epoch": epoch}))
    session.close()


if __name__ == "__main__":
    main()
