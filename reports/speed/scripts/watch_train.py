"""Watch a running training: is a late slowdown the process's or the machine's?

    python reports/speed/scripts/watch_train.py PID LOG.jsonl OUT.jsonl 100,1000,1700

Every 30 s one line of machine counters (/proc/stat: user, sys, idle, steal jiffies) and the process's
(page faults, CPU seconds, RSS, context switches). When LOG.jsonl reaches each listed step: stop the
training (SIGSTOP), time microbench.py in a fresh process, continue it (SIGCONT), then py-spy it for 60 s
at 20 Hz (OUT.jsonl.spySTEP.txt, raw format) to compare where its time goes early and late. The pauses
are in the training's own seconds (log.jsonl's sec_per_step), so leave their windows out of speed figures.
Needs py-spy beside the interpreter (`pip install py-spy`; not in requirements.txt); spy_shares.py reads
its profiles.
"""
import json
import os
import signal
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
HZ = os.sysconf("SC_CLK_TCK")


def machine() -> dict:
    f = open("/proc/stat").readline().split()[1:]
    return {"user": int(f[0]), "sys": int(f[2]), "idle": int(f[3]), "steal": int(f[7])}


def process(pid: int) -> dict:
    s = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    st = {ln.split(":")[0]: ln.split(":")[1].strip() for ln in open(f"/proc/{pid}/status")}
    return {"minflt": int(s[7]), "majflt": int(s[9]), "utime": int(s[11]) / HZ, "stime": int(s[12]) / HZ,
            "rss_mb": int(st["VmRSS"].split()[0]) // 1024, "vctx": int(st["voluntary_ctxt_switches"]),
            "nvctx": int(st["nonvoluntary_ctxt_switches"]), "threads": int(st["Threads"])}


def last_step(log: str) -> int:
    try:
        lines = open(log).read().splitlines()
        return json.loads(lines[-1])["step"] if lines else 0
    except (OSError, ValueError):
        return 0


def microbench() -> float:
    r = subprocess.run([sys.executable, os.path.join(HERE, "microbench.py")], capture_output=True, text=True)
    return float(r.stdout.split()[1])


def main(pid: int, log: str, out: str, marks: list[int]) -> None:
    py_spy = os.path.join(os.path.dirname(sys.executable), "py-spy")
    with open(out, "a") as f:
        def write(rec: dict) -> None:
            f.write(json.dumps(rec) + "\n")
            f.flush()
        while os.path.exists(f"/proc/{pid}"):
            try:
                step = last_step(log)
                if marks and step >= marks[0]:
                    marks.pop(0)
                    t = time.time()
                    os.kill(pid, signal.SIGSTOP)
                    try:
                        bench = microbench()
                    finally:                       # never leave the training stopped
                        os.kill(pid, signal.SIGCONT)
                    write({"t": t, "event": "pause", "step": step, "bench": bench, "paused_s": time.time() - t})
                    subprocess.run([py_spy, "record", "--pid", str(pid), "--rate", "20", "--duration", "60",
                                    "--native", "--format", "raw", "-o", f"{out}.spy{step}.txt"],
                                   capture_output=True)
                write({"t": time.time(), "step": step, **machine(), **process(pid)})
            except (ProcessLookupError, FileNotFoundError):
                break
            time.sleep(30)


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2], sys.argv[3], [int(s) for s in sys.argv[4].split(",")])
