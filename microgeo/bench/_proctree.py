"""Memory of a process tree, sampled from /proc (Linux): ``TreeSampler`` keeps the peak summed
RSS and PSS of a process and its descendants and the largest single-process high-water mark.
Used by the queue benchmarks (``_face_queue``)."""

from __future__ import annotations

import os
import threading

__all__ = ["TreeSampler", "tree", "tree_cpu_s"]


def _children_map() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                stat = f.read().decode(errors="replace")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        kids.setdefault(ppid, []).append(int(d))
    return kids


def tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    kids = _children_map()
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return out


def tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` and its descendants so far, reaped children
    included (``/proc/<pid>/stat`` utime, stime, cutime, cstime)."""
    ticks = 0
    for p in tree(pid):
        try:
            with open(f"/proc/{p}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        ticks += sum(int(x) for x in fields[11:15])  # fields 14-17 of proc(5)
    return ticks / os.sysconf("SC_CLK_TCK")


def _status_kib(pid: int, fields=("VmRSS", "VmHWM")) -> dict[str, int]:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                k, _, v = line.partition(":")
                if k in fields:
                    out[k] = int(v.split()[0])
    except OSError:
        pass
    return out


def _pss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class TreeSampler(threading.Thread):
    """Peak summed RSS and PSS of a process tree, and the largest single-process high-water mark."""

    def __init__(self, pid: int, interval_s: float = 0.5):
        super().__init__(daemon=True)
        self.pid, self.interval = pid, interval_s
        self.stop_event = threading.Event()
        self.peak_rss_kib = self.peak_pss_kib = self.peak_hwm_kib = 0
        self.peak_procs = 0
        self.samples = 0

    def run(self) -> None:
        while not self.stop_event.is_set():
            self.sample()
            self.stop_event.wait(self.interval)

    def sample(self) -> None:
        pids = tree(self.pid)
        rss = pss = 0
        for p in pids:
            st = _status_kib(p)
            rss += st.get("VmRSS", 0)
            self.peak_hwm_kib = max(self.peak_hwm_kib, st.get("VmHWM", 0))
            pss += _pss_kib(p)
        self.peak_rss_kib = max(self.peak_rss_kib, rss)
        self.peak_pss_kib = max(self.peak_pss_kib, pss)
        self.peak_procs = max(self.peak_procs, len(pids))
        self.samples += 1

    def stop(self) -> dict:
        self.stop_event.set()
        self.join(5)
        gib = 2.0**20
        return {
            "peak_tree_rss_gib": self.peak_rss_kib / gib,
            "peak_tree_pss_gib": self.peak_pss_kib / gib,
            "peak_process_hwm_gib": self.peak_hwm_kib / gib,
            "processes": self.peak_procs,
            "samples": self.samples,
        }
