#!/usr/bin/env python3
"""Where a step's round trip goes, hop by hop, from the marks that a `timeline` build of the
client and the service wrote into $SAMTM_TIMELINE (samtm_shm_schemas::timeline).

    python3 tools/timeline.py DIR [--skip N] [--from-step S]

Each client step (ClientSend .. ClientDone, one file per client process) is matched with the
service's marks of the same step index that lie inside it; the service's wake-up is its last
before it took the request, the client's its last before it took the response. One client at
a time: with several, steps of the same index can overlap and are dropped where they do.
Prints p10 / p50 / p90 in microseconds per hop.
"""
import argparse
import bisect
import glob
import os
import statistics
import sys

NAMES = [
    "ClientSend", "ClientSent", "ClientNotified", "ServiceWoken", "ServiceReceived",
    "ModelDone", "ServiceLoaned", "ServiceSent", "ServiceNotified", "ClientWoken",
    "ClientReceived", "ClientDone",
]
M = {n: i for i, n in enumerate(NAMES)}
UNKNOWN_STEP = 2**64 - 1

# (label, from, to): what each row measures.
HOPS = [
    ("client: iceoryx2 send", "ClientSend", "ClientSent"),
    ("client: notify the service", "ClientSent", "ClientNotified"),
    ("service wakes (after the notify)", "ClientNotified", "ServiceWoken"),
    ("service: woken to request taken", "ServiceWoken", "ServiceReceived"),
    ("request leg: sent to taken", "ClientSent", "ServiceReceived"),
    ("service: taken to model done (model included)", "ServiceReceived", "ModelDone"),
    ("service: model done to response loaned", "ModelDone", "ServiceLoaned"),
    ("service: loaned to sent (write, send)", "ServiceLoaned", "ServiceSent"),
    ("service: notify the client (and release the request)", "ServiceSent", "ServiceNotified"),
    ("client wakes (after the notify)", "ServiceNotified", "ClientWoken"),
    ("client: woken to response taken", "ClientWoken", "ClientReceived"),
    ("response leg: sent to taken", "ServiceSent", "ClientReceived"),
    ("client: decode and release", "ClientReceived", "ClientDone"),
    ("round trip (send to done)", "ClientSend", "ClientDone"),
]


def load(folder):
    files = sorted(glob.glob(os.path.join(folder, "*.tsv")))
    if not files:
        sys.exit(f"no timeline files (*.tsv) in {folder}: build with --features "
                 "samtm-shm-schemas/timeline and set SAMTM_TIMELINE")
    per_file = []
    for f in files:
        rows = []
        with open(f) as fh:
            for line in fh:
                m, step, ns = line.split("\t")
                rows.append((int(ns), int(m), int(step)))
        rows.sort()
        per_file.append(rows)
    return per_file


def split(per_file):
    """Client files hold ClientSend marks; the service's file holds ServiceReceived."""
    clients, service = [], []
    for rows in per_file:
        kinds = {m for _, m, _ in rows}
        if M["ClientSend"] in kinds:
            clients.append(rows)
        if M["ServiceReceived"] in kinds:
            service.extend(rows)
    service.sort()
    return clients, service


def steps_of(rows):
    """A client's steps: dicts of mark name -> ns, from ClientSend to ClientDone."""
    out, cur = [], None
    for ns, m, step in rows:
        name = NAMES[m]
        if name == "ClientSend":
            cur = {"step": step, "ClientSend": ns}
        elif cur is None:
            continue
        elif name == "ClientWoken":
            cur["ClientWoken"] = ns  # the last wake-up before the response
        elif name == "ClientReceived":
            cur.setdefault(name, ns)
        elif name == "ClientDone":
            cur[name] = ns
            out.append(cur)
            cur = None
        else:
            cur.setdefault(name, ns)
    return out


def attach_service(steps, service):
    times = [ns for ns, _, _ in service]
    for s in steps:
        lo = bisect.bisect_left(times, s["ClientSend"])
        hi = bisect.bisect_right(times, s["ClientDone"])
        woken = None
        for ns, m, step in service[lo:hi]:
            name = NAMES[m]
            if name == "ServiceWoken" and "ServiceReceived" not in s:
                woken = ns
            elif step == s["step"]:
                s.setdefault(name, ns)
        if woken is not None and "ServiceReceived" in s:
            s["ServiceWoken"] = woken
        if s.get("ClientWoken", 0) < s.get("ServiceNotified", float("inf")):
            s.pop("ClientWoken", None)  # the client took the response without a wake-up
    return steps


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder")
    ap.add_argument("--skip", type=int, default=2, help="first steps per client to leave out")
    args = ap.parse_args()
    clients, service = split(load(args.folder))
    steps = []
    for rows in clients:
        steps.extend(attach_service(steps_of(rows)[args.skip:], service))
    print(f"{len(steps)} steps from {len(clients)} client(s); microseconds")
    print("| hop | steps | p10 | p50 | p90 |")
    print("|---|---|---|---|---|")
    for label, a, b in HOPS:
        d = sorted((s[b] - s[a]) / 1e3 for s in steps if a in s and b in s and s[b] >= s[a])
        if not d:
            print(f"| {label} | 0 | | | |")
            continue
        p = lambda q: d[min(len(d) - 1, int(q * len(d)))]
        print(f"| {label} | {len(d)} | {p(0.1):.1f} | {statistics.median(d):.1f} | {p(0.9):.1f} |")


if __name__ == "__main__":
    main()
