#!/usr/bin/env python3
"""A Foxglove WebSocket client (as the Foxglove app is one) against a fleet's live view.

Connects with subprotocol ``foxglove.sdk.v1``, reads the server's info, channel and service
advertisements, subscribes to ``/tf`` and ``/robot/<robot>/error``, decodes samples of both
with the protobuf descriptors the channels advertise, then (unless ``--read-only``) calls
``/formation/set`` (a shape change, which must be taken) and ``/formation/set`` with a
spacing the fleet refuses (which must come back as the fleet's refusal), and
``/formation/get``.

Prints one JSON document on stdout: the topics, their schemas, samples decoded, and each
call's outcome, for the Rust test to check. Exits 1 with a message on any protocol error.
"""

import argparse
import base64
import json
import struct
import sys
import time

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 1
SERVICE_CALL_RESPONSE = 3


def fail(why):
    print(f"live_client: {why}", file=sys.stderr)
    sys.exit(1)


def message_class(schema_name, schema_b64):
    """The protobuf class of a channel, from its advertised FileDescriptorSet alone."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class Live:
    def __init__(self, url, timeout):
        self.ws = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout, max_size=64 * 1024 * 1024)
        if self.ws.subprotocol != SUBPROTOCOL:
            fail(f"server chose subprotocol {self.ws.subprotocol!r}, not {SUBPROTOCOL}")
        self.timeout = timeout
        self.info = None
        self.channels = {}  # id -> advertised channel
        self.services = {}  # name -> advertised service
        self.subscriptions = {}  # subscription id -> channel
        self.samples = {}  # topic -> decoded samples (dicts of a few fields)
        self.responses = {}  # call id -> ("ok", text) | ("refused", message)

    def pump(self, until, what, timeout=None, must=True):
        """Reads messages until `until()` holds: True. After the timeout (the client's
        own unless given) it fails, or returns False when not `must`."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while not until():
            left = deadline - time.monotonic()
            try:
                if left <= 0:
                    raise TimeoutError
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                if must:
                    fail(f"timed out waiting for {what}")
                return False
            if isinstance(frame, str):
                self.on_text(json.loads(frame))
            else:
                self.on_binary(frame)
        return True

    def on_text(self, msg):
        op = msg.get("op")
        if op == "serverInfo":
            self.info = msg
        elif op == "advertise":
            for channel in msg["channels"]:
                self.channels[channel["id"]] = channel
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(cid, None)
        elif op == "advertiseServices":
            for service in msg["services"]:
                self.services[service["name"]] = service
        elif op == "serviceCallFailure":
            self.responses[msg["callId"]] = ("refused", msg["message"])

    def on_binary(self, frame):
        opcode = frame[0]
        if opcode == MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            channel = self.subscriptions.get(sub_id)
            if channel is None:
                fail(f"message for unknown subscription {sub_id}")
            decoded = channel["class"].FromString(frame[13:])
            self.samples.setdefault(channel["topic"], []).append((log_time, decoded))
        elif opcode == SERVICE_CALL_RESPONSE:
            _service_id, call_id, encoding_length = struct.unpack_from("<III", frame, 1)
            encoding = frame[13 : 13 + encoding_length].decode()
            payload = frame[13 + encoding_length :].decode()
            self.responses[call_id] = ("ok", payload, encoding)

    def topic(self, name):
        return next((c for c in self.channels.values() if c["topic"] == name), None)

    def subscribe(self, topics):
        subs = []
        for i, name in enumerate(topics, start=max(self.subscriptions, default=0) + 1):
            channel = self.topic(name)
            if channel["encoding"] != "protobuf" or channel["schemaEncoding"] != "protobuf":
                fail(f"{name}: encoding {channel['encoding']}/{channel['schemaEncoding']}, not protobuf")
            channel["class"] = message_class(channel["schemaName"], channel["schema"])
            self.subscriptions[i] = channel
            subs.append({"id": i, "channelId": channel["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def call(self, call_id, name, request, raw=None):
        """Calls service `name` with `request` as JSON, or with the bytes `raw` as they are."""
        service = self.services[name]
        payload = raw if raw is not None else json.dumps(request).encode()
        encoding = b"json"
        frame = struct.pack("<BIII", 2, service["id"], call_id, len(encoding)) + encoding + payload
        self.ws.send(frame)
        self.pump(lambda: call_id in self.responses, f"the answer of {name}")
        return self.responses[call_id]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--robot", default="f1")
    ap.add_argument("--samples", type=int, default=5, help="samples wanted on each subscribed topic")
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--shape", default="line")
    ap.add_argument("--spacing", type=float, default=0.3)
    ap.add_argument("--read-only", action="store_true", help="call no service")
    ap.add_argument(
        "--channels",
        default="",
        help="comma-separated topics that must all be advertised before the report (the server "
        "advertises a channel once it has a first message for it: /scene, say, a few ticks in)",
    )
    args = ap.parse_args()

    live = Live(args.url, args.timeout)
    error_topic = f"/robot/{args.robot}/error"
    wanted = ["/tf", error_topic]
    live.pump(
        lambda: live.info is not None and all(live.topic(t) for t in wanted) and "/formation/set" in live.services,
        f"the server's info, channels {wanted} and services",
    )
    live.subscribe(wanted)
    # The server can refuse a subscription sent just after a channel's advertisement
    # ("attempted to subscribe to unknown channel", a race in the server, seen once in
    # many runs), as an app would see it: subscribe again, with new ids, to the topics
    # still silent, every few seconds until the timeout.
    deadline = time.monotonic() + args.timeout
    enough = lambda: all(len(live.samples.get(t, [])) >= args.samples for t in wanted)
    while not live.pump(enough, "samples", timeout=min(5.0, max(0.0, deadline - time.monotonic())), must=False):
        if time.monotonic() >= deadline:
            fail(f"timed out waiting for {args.samples} samples on each of {wanted}")
        silent = [t for t in wanted if not live.samples.get(t)]
        if silent:
            live.subscribe(silent)
    calls = {}
    if not args.read_only:
        calls["set"] = list(live.call(1, "/formation/set", {"shape": args.shape, "spacing": args.spacing}))
        calls["refused"] = list(live.call(2, "/formation/set", {"shape": args.shape, "spacing": -1}))
        calls["get"] = list(live.call(3, "/formation/get", {}))
        calls["unknown"] = list(live.call(4, "/formation/get", {"robot": "nobody"}))
        # A hostile client: a request that is not a JSON object, refused by the live view itself.
        calls["malformed"] = list(live.call(5, "/formation/set", None, raw=b"[1, \xff"))
    expected = [t for t in args.channels.split(",") if t]
    live.pump(lambda: all(live.topic(t) for t in expected), f"the channels {expected}")
    live.ws.close()

    errors = [s for _, s in live.samples[error_topic]]
    tfs = [s for _, s in live.samples["/tf"]]
    report = {
        "server": live.info.get("name"),
        "capabilities": sorted(live.info.get("capabilities", [])),
        "topics": sorted(c["topic"] for c in live.channels.values()),
        "schemas": {c["topic"]: c["schemaName"] for c in live.channels.values()},
        "services": sorted(live.services),
        "error_samples": [
            {"robot_id": e.robot_id, "tick": e.tick, "x_e": e.error.x_e if e.HasField("error") else None}
            for e in errors
        ],
        "tf_children": sorted({t.child_frame_id for m in tfs for t in m.transforms}),
        "log_times_increase": all(a <= b for (a, _), (b, _) in zip(live.samples[error_topic], live.samples[error_topic][1:])),
        "calls": calls,
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
