"""Opening a stock Zenoh session onto a Flotilla fleet, for the test clients: as a peer
listening on loopback only (peers connect to each other's advertised locators), or as a
client (as a host tool reaches a compose fleet through its published port); over plain TCP
(a fleet run --insecure) or mutual TLS with an identity's files from a PKI folder or bundle
(`flotilla pki init` / `bundle`)."""

import json

import zenoh


def open_session(endpoint, client=False, pki=None, who="operator-operator"):
    """A session; with `pki` (a folder), mutual TLS as `who` (the files' stem, ROLE-ID)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"' if client else '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if not client:
        # Listen in the scheme the peer dials (quic/ or tls/ with a PKI, tcp/ without).
        scheme = endpoint.split("/", 1)[0]
        conf.insert_json5("listen/endpoints", json.dumps([f"{scheme}/127.0.0.1:0"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if pki:
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": f"{pki}/ca.crt",
            "connect_certificate": f"{pki}/{who}.crt",
            "connect_private_key": f"{pki}/{who}.key",
            "listen_certificate": f"{pki}/{who}.crt",
            "listen_private_key": f"{pki}/{who}.key",
            "enable_mtls": True,
            "verify_name_on_connect": False,
        }))
    return zenoh.open(conf)


def get_options(payload=None, encoding=None, timeout=5.0):
    """Keyword arguments of a `session.get`: a payload and its encoding only when given."""
    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    if encoding is not None:
        kwargs["encoding"] = encoding
    return kwargs
