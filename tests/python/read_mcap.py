"""An independent reader of Flotilla MCAP recordings: the PyPI packages `mcap` and
`mcap-protobuf-support` only, nothing of Flotilla's installed. Every message of every
channel is decoded from the schema embedded in the file alone.

Usage: read_mcap.py FILE.mcap

Prints one JSON object:
  {"messages": {topic: count}, "metadata": {name: {key: value}}, "attachments": [name],
   "errors": [message], "rms": {robot: {"x": m, "y": m, "theta_deg": deg}},
   "log_time": {"first": ns, "last": ns} (null for a file without messages),
   "first_tick": {topic: tick}, "last_tick": {topic: tick}}
where "first_tick" and "last_tick" are the smallest and largest `tick` field of each topic
whose messages have one, and "rms" is the RMS of each follower's error posture (x_e, y_e, theta_e of
flotilla.v1.TrackingErrorSample.error) over the file's /robot/<id>/error messages.

Exits 1 (with the reason on stderr) if the file is not a complete MCAP file (a recording
cut short by a crash has no footer: repair it with flotilla_record::recover first) or if any
message fails to decode; 2 on bad usage.
"""

import json
import math
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

MAGIC = b"\x89MCAP0\r\n"
MAX_ERRORS = 20


def fail(result, reason):
    result["errors"].append(reason)
    print(json.dumps(result, sort_keys=True))
    print(f"read_mcap.py: {reason}", file=sys.stderr)
    sys.exit(1)


def main(argv):
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[3], file=sys.stderr)
        return 2
    path = argv[1]
    result = {"messages": {}, "metadata": {}, "attachments": [], "errors": [], "rms": {},
              "log_time": None, "first_tick": {},
              "last_tick": {}}
    try:
        stream = open(path, "rb")
    except OSError as e:
        fail(result, f"{path}: cannot open: {e}")
    with stream:
        head = stream.read(len(MAGIC))
        if head != MAGIC:
            fail(result, f"{path}: not an MCAP file (starts with {head!r})")
        stream.seek(0, 2)
        size = stream.tell()
        stream.seek(max(size - len(MAGIC), 0))
        if size < 2 * len(MAGIC) or stream.read(len(MAGIC)) != MAGIC:
            fail(result, f"{path}: cut short ({size} bytes, no footer and end magic): "
                         "repair it with flotilla_record::recover first")
        stream.seek(0)

        try:
            reader = make_reader(stream)
            factory = DecoderFactory()
            decoders = {}
            squares = {}  # robot -> [n, sum x^2, sum y^2, sum theta_deg^2]
            failures = 0
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                result["messages"][topic] = result["messages"].get(topic, 0) + 1
                span = result["log_time"] or {"first": message.log_time, "last": message.log_time}
                span["first"] = min(span["first"], message.log_time)
                span["last"] = max(span["last"], message.log_time)
                result["log_time"] = span
                if channel.id not in decoders:
                    name = schema.name if schema else None
                    try:
                        decoder = factory.decoder_for(channel.message_encoding, schema)
                        if decoder is None:
                            result["errors"].append(f"{topic}: no protobuf decoder (message encoding "
                                                    f"{channel.message_encoding!r}, schema {name!r})")
                    except Exception as e:  # a broken schema: reported once per channel
                        decoder = None
                        result["errors"].append(f"{topic}: cannot build a decoder from schema {name!r}: {e}")
                    decoders[channel.id] = decoder
                decoder = decoders[channel.id]
                if decoder is None:
                    failures += 1
                    continue
                try:
                    decoded = decoder(message.data)
                except Exception as e:
                    failures += 1
                    if len(result["errors"]) < MAX_ERRORS:
                        result["errors"].append(f"{topic}: message at log time {message.log_time} "
                                                f"does not decode as {schema.name}: {e}")
                    continue
                tick = getattr(decoded, "tick", None)
                if isinstance(tick, int):
                    first = result["first_tick"].get(topic)
                    result["first_tick"][topic] = tick if first is None else min(first, tick)
                    last = result["last_tick"].get(topic)
                    result["last_tick"][topic] = tick if last is None else max(last, tick)
                parts = topic.split("/")
                if len(parts) == 4 and parts[1] == "robot" and parts[3] == "error":
                    e = decoded.error
                    acc = squares.setdefault(parts[2], [0, 0.0, 0.0, 0.0])
                    acc[0] += 1
                    acc[1] += e.x_e ** 2
                    acc[2] += e.y_e ** 2
                    acc[3] += math.degrees(e.theta_e) ** 2
            for robot, (n, sx, sy, st) in sorted(squares.items()):
                result["rms"][robot] = {"x": math.sqrt(sx / n), "y": math.sqrt(sy / n),
                                        "theta_deg": math.sqrt(st / n)}
            for record in reader.iter_metadata():
                result["metadata"][record.name] = dict(record.metadata)
            result["attachments"] = [a.name for a in reader.iter_attachments()]
        except Exception as e:  # the mcap reader's own errors: a damaged file
            fail(result, f"{path}: cannot read: {type(e).__name__}: {e}")

    if failures:
        fail(result, f"{path}: {failures} messages failed to decode")
    print(json.dumps(result, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
