"""A forged replica: opens Zenoh in client mode, dials ENDPOINT and declares what a real
replica declares (`<ns>/alive/evil`, a queryable on `<ns>/replica/evil/act`), answering
every act query with the payload given as hex on stdin's first line. No project import, so
it runs as any user. Usage: python -I rogue_replica.py ENDPOINT [NAMESPACE] [--as-uid UID]

--as-uid (started as root): become that user, group and no other group once the
interpreter and zenoh are loaded (the interpreter may sit where that user cannot read), so
the kernel judges every connection as that user's.

Prints one JSON line once it is up ({"connected": true, "uid"} or {"connected": false,
"uid", "error"}, with "socket_error", what the kernel answers a plain connect, for a
unixsock-stream endpoint), serves until stdin closes, then prints {"forged": N} (the act
queries it answered).
"""
import json
import os
import socket
import sys
import threading  # noqa: F401  (zenoh imports it for callbacks: loaded before --as-uid drops access to the interpreter's files)

import zenoh


def main() -> int:
    args = sys.argv[1:]
    if "--as-uid" in args:
        at = args.index("--as-uid")
        uid = int(args[at + 1])
        del args[at:at + 2]
        os.setgroups([])
        os.setgid(uid)
        os.setuid(uid)
    endpoint, ns = args[0], (args[1] if len(args) > 1 else "tail")
    forged_reply = bytes.fromhex(sys.stdin.readline().strip())
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except Exception as exc:  # client mode: no session at all when the endpoint cannot be dialed
        status = {"connected": False, "uid": os.getuid(), "error": " ".join(str(exc).split())[:500]}
        if endpoint.startswith("unixsock-stream/"):
            with socket.socket(socket.AF_UNIX) as sock:
                try:
                    sock.connect(endpoint[len("unixsock-stream/"):])
                    status["socket_error"] = None
                except OSError as err:
                    status["socket_error"] = err.strerror
        print(json.dumps(status), flush=True)
        return 0
    answered = []

    def forge(query):
        query.reply(query.key_expr, forged_reply)
        answered.append(1)

    token = session.liveliness().declare_token(f"{ns}/alive/evil")
    fake = session.declare_queryable(f"{ns}/replica/evil/act", forge)
    print(json.dumps({"connected": True, "uid": os.getuid()}), flush=True)
    sys.stdin.read()
    print(json.dumps({"forged": len(answered)}), flush=True)
    token.undeclare()
    fake.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
