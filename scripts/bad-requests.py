#!/usr/bin/env python3
"""A battery of malformed requests against a running gaze daemon (issue 31's first figure):
every combination below on a fresh connection, raw bytes over TCP, and what came back.
Prints the count of distinct requests, the statuses by count, any 5xx, and whether the
daemon still answers /healthz afterwards. Not a test: a figure for the notes.

  scripts/bad-requests.py 127.0.0.1:8080 [token]
"""
import itertools, json, socket, sys, collections

host, port = sys.argv[1].rsplit(":", 1)
port = int(port)
token = sys.argv[2] if len(sys.argv) > 2 else None

def send(raw, timeout=5.0):
    s = socket.create_connection((host, port), timeout=timeout)
    try:
        s.sendall(raw)
        data = b""
        while True:
            try:
                chunk = s.recv(65536)
            except socket.timeout:
                return "timeout"
            except ConnectionResetError:
                return "reset" if not data else status(data)
            if not chunk:
                break
            data += chunk
        return status(data) if data else "closed"
    finally:
        s.close()

def status(data):
    line = data.split(b"\r\n", 1)[0]
    parts = line.split(b" ")
    return parts[1].decode(errors="replace") if len(parts) > 1 else "garbage"

paths = ["/api/v1/look", "/api/v1/pose", "/api/v1/state", "/api/v1/looks/%FF/snapshot.jpg",
         "/api/v1/presets/..%2F..%2Fetc", "/api/v1/jobs/-1", "/api/v1/jobs/99999999999999999999",
         "/api/v1/watches/abc", "/api/v1/patrols/%00", "/api/v1/hooks/slack", "/api/v1/hooks/discord",
         "/api/v1/hooks/telegram", "/" + "a" * 5000, "/api/v1/privacy", "*"]
methods = ["GET", "POST", "DELETE", "PUT", "BREW", "G\x00T"]
bodies = [b"", b"{", b"[]", b"null", b'{"instruction":""}', b'{"instruction":"\x07"}',
          b'{"instruction":' + b'"x"' * 2 + b"}", b'{"joints":[1e309,0,0,0]}', b'{"joints":["a"]}',
          b'{"on":"yes"}', json.dumps({"instruction": "find the mug" * 500}).encode(),
          b"\xff\xfe\x00"]
ctypes = [None, "application/json", "text/plain", "application/json; charset=latin1"]
extra = [b"", b"Host: evil.example\r\n", b"Host: a\r\nHost: b\r\n", b"Origin: null\r\n",
         b"Content-Length: -1\r\n", b"Content-Length: 99999999999\r\n", b"Transfer-Encoding: chunked\r\n"]

statuses = collections.Counter()
bad = []
n = 0
auth = f"Authorization: Bearer {token}\r\n".encode() if token else b""
for i, (m, p, b, c, x) in enumerate(itertools.product(methods, paths, bodies, ctypes, extra)):
    # 6 × 15 × 12 × 4 × 7 = 30240 combinations; take a spread of them.
    if i % 37:
        continue
    head = f"{m} {p} HTTP/1.1\r\n".encode(errors="replace")
    if b"Host:" not in x:
        head += f"Host: {host}:{port}\r\n".encode()
    head += auth + x
    if c:
        head += f"Content-Type: {c}\r\n".encode()
    if b"Content-Length" not in x and b"Transfer-Encoding" not in x:
        head += f"Content-Length: {len(b)}\r\n".encode()
    raw = head + b"Connection: close\r\n\r\n" + b
    st = send(raw)
    n += 1
    statuses[st] += 1
    if st.startswith("5") or st in ("reset", "garbage"):
        bad.append((st, raw[:120]))
print(f"{n} distinct malformed requests: " + ", ".join(f"{k} ×{v}" for k, v in sorted(statuses.items())))
for st, raw in bad[:20]:
    print(f"  {st}: {raw!r}")
print("healthz after:", send(f"GET /api/v1/healthz HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n\r\n".encode()))
