"""A stand-in for systemd's notify socket inside the test VM (stdlib only; run with -I -S).

Binds an AF_UNIX datagram socket at ARGV[1] and appends every datagram the daemon sends
(``READY=1``, ``STATUS=...``, ``STOPPING=1``, ...) to the text file ARGV[2], one line each:
``<guest epoch seconds> <payload with newlines as " | ">``. The guest script reads that file to
know when the daemon is ready and how many frames it has received.
"""

import os
import socket
import sys
import time


def main() -> int:
    path, out = sys.argv[1], sys.argv[2]
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    with open(out, "a", encoding="utf-8") as f:
        f.write(f"{time.time():.6f} LISTENING\n")
        f.flush()
        while True:
            data = sock.recv(65536)
            text = data.decode("utf-8", "replace").replace("\n", " | ")
            f.write(f"{time.time():.6f} {text}\n")
            f.flush()


if __name__ == "__main__":
    sys.exit(main())
