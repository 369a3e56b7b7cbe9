#!/usr/bin/env python3
"""Receive mocapd's OSC / VMC stream with python-osc and print what arrived, as one JSON object.

Usage: osc_receiver.py [--host 127.0.0.1] [--port 39639] [--seconds 20] [--idle 1.5]

Used by tests/tests/stream_vmc.rs (pip install python-osc==1.10.2). Binds a pythonosc
BlockingOSCUDPServer, prints "ready" on its own line once it listens, then collects the messages
/VMC/Ext/OK, /VMC/Ext/T, /VMC/Ext/Tra/Pos, /VMC/Ext/Root/Pos, /VMC/Ext/Bone/Pos, /mocap/frame and
/mocap/marker through a pythonosc
Dispatcher until --seconds have passed, or --idle seconds passed without a packet after the first
one. Then it prints one JSON line:

  {"packets": [{"recv_time": s since the Unix epoch (time.time() at receipt),
                "time_tag": the bundle's raw 64-bit OSC time tag (int; null for a bare message),
                "time_tag_s": the same as python-osc decodes it, Unix seconds (float; null),
                "messages": [[address, arg, ...], ...]}, ...],
   "unhandled": number of messages with other addresses}

Exit status: 0 ok, 2 cannot bind, 3 python-osc cannot be imported.
"""

import argparse
import json
import struct
import sys
import time

try:
    from pythonosc import dispatcher, osc_bundle, osc_server
except ImportError as e:  # pragma: no cover
    print(f"cannot import python-osc: {e}", file=sys.stderr)
    sys.exit(3)

ADDRESSES = [
    "/VMC/Ext/OK",
    "/VMC/Ext/T",
    "/VMC/Ext/Tra/Pos",
    "/VMC/Ext/Root/Pos",
    "/VMC/Ext/Bone/Pos",
    "/mocap/frame",
    "/mocap/marker",
]


class RecordingDispatcher(dispatcher.Dispatcher):
    """A Dispatcher that also notes each packet's arrival time and bundle time tag."""

    def __init__(self):
        # strict_timing=False: never sleep until a time tag (ours are capture times, in the past).
        super().__init__(strict_timing=False)
        self.packets = []
        self.unhandled = 0
        self.last_packet = None

    def call_handlers_for_packet(self, data, client_address):
        now = time.time()
        self.last_packet = now
        tag = tag_s = None
        if osc_bundle.OscBundle.dgram_is_bundle(data):
            tag = struct.unpack(">Q", data[8:16])[0]
            tag_s = osc_bundle.OscBundle(data).timestamp
        self.packets.append({"recv_time": now, "time_tag": tag, "time_tag_s": tag_s, "messages": []})
        return super().call_handlers_for_packet(data, client_address)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=39639)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--idle", type=float, default=1.5)
    args = ap.parse_args()

    disp = RecordingDispatcher()

    def collect(address, *osc_args):
        disp.packets[-1]["messages"].append([address, *osc_args])

    def other(address, *osc_args):
        disp.unhandled += 1

    for a in ADDRESSES:
        disp.map(a, collect)
    disp.set_default_handler(other)

    try:
        server = osc_server.BlockingOSCUDPServer((args.host, args.port), disp)
    except OSError as e:
        print(f"cannot bind {args.host}:{args.port}: {e}", file=sys.stderr)
        sys.exit(2)
    try:
        import socket

        server.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    except OSError:
        pass
    server.timeout = 0.05
    print("ready", flush=True)
    end = time.time() + args.seconds
    while time.time() < end:
        server.handle_request()
        if disp.last_packet is not None and time.time() - disp.last_packet > args.idle:
            break
    server.server_close()
    print(json.dumps({"packets": disp.packets, "unhandled": disp.unhandled}), flush=True)


if __name__ == "__main__":
    main()
