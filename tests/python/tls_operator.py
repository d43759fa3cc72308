"""A stock Zenoh client (eclipse-zenoh, nothing of Flotilla's) as a secured fleet's operator:
mutual TLS with the operator's certificate from the fleet's PKI folder, as a client through
the plant's port. Changes the formation and prints the reply's JSON; with a follower's
certificate instead (argument 4), prints what came back (nothing: the policy refuses).

usage: tls_operator.py ENDPOINT FLEET PKI_DIR [IDENTITY_FILE_STEM]"""

import json
import sys

from fleet_session import open_session


def main():
    endpoint, fleet, pki = sys.argv[1:4]
    who = sys.argv[4] if len(sys.argv) > 4 else "operator-operator"
    session = open_session(endpoint, client=True, pki=pki, who=who)
    replies = []
    for _ in range(20):
        replies = list(session.get(f"flotilla/{fleet}/formation?shape=wedge;spacing=0.4", timeout=2.0))
        if replies:
            break
    out = [r.ok.payload.to_string() if r.ok else "refused: " + r.err.payload.to_string() for r in replies]
    print(json.dumps(out))
    session.close()


if __name__ == "__main__":
    main()
