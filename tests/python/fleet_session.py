"""Opening a stock Zenoh session onto a Flotilla fleet, for the test clients: as a peer
listening on loopback only (peers connect to each other's advertised locators), or as a
client (as a host tool reaches a compose fleet through its published port)."""

import json

import zenoh


def open_session(endpoint, client=False):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"' if client else '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if not client:
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def get_options(payload=None, encoding=None, timeout=5.0):
    """Keyword arguments of a `session.get`: a payload and its encoding only when given."""
    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    if encoding is not None:
        kwargs["encoding"] = encoding
    return kwargs
