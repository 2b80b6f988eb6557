"""The reliability campaign (issue 5): the wire fuzz of both processes (`sitl.tools.fuzz`),
the link-fault runs of scenario 2 over the lossy proxy and through blackouts, and the
signing attacks of tests/test_signing.py; one table, and the same as JSON.

    python -m sitl.tools.campaign --quick            # the fast part (CI, through tests/test_fuzz.py)
    python -m sitl.tools.campaign --json out.json    # the full campaign, on demand

Sessions:
    fuzz mix      every kind of `sitl.tools.fuzz` that neither process is known to fail on,
                  balanced by datagram count, into each process (quick: QUICK_N
                  datagrams each; full: FULL_N);
    fuzz probes   one session per kind a process is known to fail on (PROBES), so that
                  the mix still says something: reported, not hidden;
    link (full)   scenario 2, lockstep over UDP: clean, 10 % loss + 20 ms jitter both
                  ways (baseline vs lpv), a 200 ms and a 1.5 s blackout (lpv);
    real time (full, unless --no-realtime) scenario 2 over UDP at --speed 1 through the
                  proxy with each delay of --realtime-delays (default 5, 10, 20, 30 ms)
                  and 10 ms of jitter, beside --load busy processes (default 2):
                  baseline vs lpv, survival (failed / failure) reported per run;
    signing (full, --signing) the process attacks of tests/test_signing.py, by pytest.
Exit status: 0 when the mix had no crash, stall, late answer or bad command, 1
otherwise; 2 on bad arguments.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from companion.core.config import ConfigError
from companion.logs.mcaplog import read_messages
from . import fuzz, fuzz_session

QUICK_N = 1500                     # hostile datagrams per process, quick mode
FULL_N = 12000                     # ... full mode (the issue asks for at least 10,000)
PROBE_N = 200                      # per known-failing kind
SCENARIO_TIMEOUT_S = 1200.0
PROBES: dict = {
    # kind -> why, for kinds a process is known to fail on: probed alone so that the mix
    # still says something. Empty now: the three the first campaign found (one ATTITUDE
    # stamped in the future locked the companion out; the vehicle obeyed commands from
    # any id; a 64 KB datagram of tiny frames put the companion seconds behind) are fixed
    # (link.TIMELINE_SWITCH, vehicle --companion-id, companion.link.framing) and in the mix.
    "companion": {},
    "sitl": {},
}
LINK_RUNS = (
    ("clean", "baseline,lpv", []),
    ("loss 10 %, jitter 20 ms", "baseline,lpv", ["--loss", "0.1", "--jitter-ms", "20"]),
    ("blackout 200 ms", "lpv", ["--blackout", "8:0.2"]),
    ("blackout 1.5 s", "lpv", ["--blackout", "8:1.5"]),
)
REALTIME_DELAYS_MS = (5.0, 10.0, 20.0, 30.0)
REALTIME_JITTER_MS = 10.0
REALTIME_LOAD = 2                  # busy processes beside the chain


def realtime_runs(delays_ms) -> tuple:
    """LINK_RUNS-shaped rows of the real-time chain: --speed 1 with each delay."""
    return tuple((f"speed 1, delay {d:g} ms, jitter {REALTIME_JITTER_MS:g} ms",
                  "baseline,lpv", ["--speed", "1", "--delay-ms", repr(float(d)),
                                   "--jitter-ms", repr(REALTIME_JITTER_MS)])
                 for d in delays_ms)


SIGNING_TESTS = ("test_unsigned_wrong_key_and_replayed_commands_are_all_rejected",
                 "test_forged_future_timestamp_does_not_lock_out_the_companion",
                 "test_companion_rejects_unsigned_and_wrongly_signed_telemetry")


def mix_kinds(target: str) -> list[str]:
    kinds = fuzz.COMPANION_KINDS if target == "companion" else fuzz.SITL_KINDS
    return [k for k in kinds if k not in PROBES[target]]


def run_fuzz(out: Path, n: int, seed: int, probes: bool, max_wall_s: float) -> list[dict]:
    sessions = []
    for target, f in (("companion", fuzz_session.fuzz_companion), ("sitl", fuzz_session.fuzz_sitl)):
        r = f(out / f"fuzz_{target}_mix", n, seed, kinds=mix_kinds(target),
              max_wall_s=max_wall_s)
        sessions.append({"session": "mix", **r.as_dict()})
        if not probes:
            continue
        for kind, why in PROBES[target].items():
            r = f(out / f"fuzz_{target}_{kind}", PROBE_N, seed, kinds=[kind],
                  max_wall_s=max_wall_s)
            sessions.append({"session": f"probe {kind}", "known": why, **r.as_dict()})
    return sessions


def failures(s: dict) -> dict:
    """What counts against a fuzz session: crashes, stalls, late answers, bad commands
    out (or applied), commands applied from a foreign source."""
    return {"crashes": int(s["crashed"]), "stalls": len(s["stalls"]), "late": s["late"],
            "bad_commands": s["n_bad_out"], "foreign_applied": s["foreign_applied"]}


def run_link(out: Path, seed: int, runs=LINK_RUNS, prefix: str = "link") -> list[dict]:
    """One row per controller of each of `runs` (name, controllers, scenario options)."""
    rows = []
    for i, (name, controllers, extra) in enumerate(runs):
        d = out / f"{prefix}_{i}"
        cmd = [sys.executable, "-m", "companion.cli", "scenario", "2", "--transport", "udp",
               "--controller", controllers, "--seed", str(seed), "--out", str(d),
               "--no-plots", *extra]
        t0 = time.monotonic()
        res = subprocess.run(cmd, cwd=fuzz.ROOT, capture_output=True, text=True,
                             timeout=SCENARIO_TIMEOUT_S)
        wall = time.monotonic() - t0
        metrics = {}
        if (d / "metrics.json").is_file():
            metrics = json.loads((d / "metrics.json").read_text())["runs"]
        for ctrl in controllers.split(","):
            m = metrics.get(ctrl, {})
            row = {"run": name, "controller": ctrl, "rc": res.returncode,
                   "wall_s": round(wall, 1), "crashed": m.get("crashed"),
                   "failed": m.get("failed"), "failure": m.get("failure"),
                   "z_max_dev_after_fault_m": m.get("z_max_dev_after_fault_m"),
                   "ise_pos_m2s": m.get("ise_pos_m2s"),
                   "error": res.stderr.strip().splitlines()[-1:] if res.returncode else []}
            row.update(_link_logs(d, ctrl))
            rows.append(row)
    return rows


def run_realtime(out: Path, seed: int, delays_ms, load: int) -> list[dict]:
    """The real-time runs with `load` busy processes (a loaded CPU) beside the chain."""
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(load)]
    try:
        return run_link(out, seed, realtime_runs(delays_ms), prefix="realtime")
    finally:
        for p in busy:
            p.kill()
            p.wait()


def _link_logs(d: Path, ctrl: str) -> dict:
    """Failsafe entries, lockstep timeouts and dropped packets from one run's logs."""
    out = {"failsafe_entries": None, "failsafe_regained": None, "lockstep_timeouts": None,
           "stale_events": None, "packets_dropped": None, "logs_readable": False}
    sitl, comp = d / f"sitl_{ctrl}.mcap", d / f"companion_{ctrl}.mcap"
    if sitl.is_file() and comp.is_file():
        srec = list(read_messages(sitl))
        crec = list(read_messages(comp))
        stats = [m for t, _, m in srec if t == "/stats"]
        if stats:
            out["failsafe_entries"] = stats[-1].get("failsafe_entries")
            out["lockstep_timeouts"] = stats[-1].get("lockstep_timeouts")
        out["failsafe_regained"] = sum(1 for t, _, m in srec if t == "/events"
                                       and "regained" in str(m.get("text", "")))
        out["stale_events"] = sum(1 for t, _, m in crec if t == "/events"
                                  and "stale" in str(m.get("text", "")))
        out["logs_readable"] = bool(stats) and any(t == "/stats" for t, _, _ in crec)
    netem = d / f"netem_{ctrl}.json"
    if netem.is_file() and netem.read_text().strip():
        n = json.loads(netem.read_text().strip().splitlines()[-1])
        out["packets_dropped"] = n.get("dropped", 0) + n.get("blackout_dropped", 0)
    return out


def run_signing() -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
           str(fuzz.ROOT / "tests" / "test_signing.py"), "-k", " or ".join(SIGNING_TESTS)]
    t0 = time.monotonic()
    res = subprocess.run(cmd, cwd=fuzz.ROOT, capture_output=True, text=True,
                         timeout=SCENARIO_TIMEOUT_S)
    tail = res.stdout.strip().splitlines()[-1:] if res.stdout.strip() else []
    return {"tests": list(SIGNING_TESTS), "passed": res.returncode == 0,
            "summary": tail[0] if tail else "", "wall_s": round(time.monotonic() - t0, 1)}


# --------------------------------------------------------------------------- table


def format_table(doc: dict) -> str:
    lines = [f"campaign ({doc['mode']}), seed {doc['seed']}", "",
             "wire fuzz: per session"]
    head = (f"{'target':9s} {'session':20s} {'tried':>6s} {'crash':>5s} {'stall':>5s} "
            f"{'late':>5s} {'badcmd':>6s} {'foreign':>7s} {'rej.exp':>7s} {'rej.cnt':>7s} "
            f"{'lost':>5s} {'steps':>6s} {'recov':>5s}")
    lines.append(head)
    for s in doc["fuzz"]:
        f = failures(s)
        lines.append(
            f"{s['target']:9s} {s['session'][:20]:20s} {s['total_tried']:6d} "
            f"{f['crashes']:5d} {f['stalls']:5d} {f['late']:5d} {f['bad_commands']:6d} "
            f"{f['foreign_applied']:7d} {sum(s['expected'].values()):7d} "
            f"{sum(s['counted'].values()):7d} {s['lost']:5d} {s['steps']:6d} "
            f"{'yes' if s['recovered'] else 'NO':>5s}")
    lines += ["", "wire fuzz: inputs tried per kind (mix sessions)",
              f"{'kind':15s} {'companion':>9s} {'sitl':>6s}"]
    mixes = {s["target"]: s for s in doc["fuzz"] if s["session"] == "mix"}
    for kind in fuzz.KINDS:
        c = mixes.get("companion", {}).get("tried", {}).get(kind, "-")
        v = mixes.get("sitl", {}).get("tried", {}).get(kind, "-")
        lines.append(f"{kind:15s} {c!s:>9s} {v!s:>6s}")
    lines += ["", "rejections that must be counted (mix): expected >= / counted",
              f"{'target':9s} {'counter':25s} {'expected':>8s} {'counted':>8s}"]
    for t, s in mixes.items():
        for key in sorted(set(s["expected"]) | set(s["counted"])):
            lines.append(f"{t:9s} {key:25s} {s['expected'].get(key, 0):8d} "
                         f"{s['counted'].get(key, 0):8d}")
    for key, title in (("link", "link faults: scenario 2 over UDP (lockstep)"),
                       ("realtime", f"real time: scenario 2 over UDP at speed 1, "
                                    f"{doc.get('load', 0)} busy processes beside it")):
        if doc.get(key):
            lines += _link_table(doc[key], title)
    if doc.get("signing"):
        sg = doc["signing"]
        lines += ["", f"signing attacks (tests/test_signing.py): "
                      f"{'passed' if sg['passed'] else 'FAILED'} ({sg['summary']})"]
    probes = [s for s in doc["fuzz"] if s["session"].startswith("probe")]
    if probes:
        lines += ["", "known failures (probes):"]
        for s in probes:
            lines.append(f"  {s['target']} {s['session']}: {s['known']}")
    return "\n".join(lines)


def _link_table(rows: list, title: str) -> list[str]:
    lines = ["", title,
             f"{'run':34s} {'controller':10s} {'failure':>13s} {'z_dev_m':>8s} "
             f"{'ise_m2s':>8s} {'failsafe':>8s} {'regained':>8s} {'stale':>5s} "
             f"{'timeouts':>8s} {'dropped':>7s} {'logs':>4s}"]
    for r in rows:
        f = r.get("failure")
        failure = "-" if not r.get("failed") else (
            f"{f['name']}@{f['t_s']:.1f}" if isinstance(f, dict) else "yes")
        lines.append(
            f"{r['run'][:34]:34s} {r['controller']:10s} {failure[:13]:>13s} "
            f"{_f(r['z_max_dev_after_fault_m']):>8s} {_f(r['ise_pos_m2s'], 5):>8s} "
            f"{_i(r['failsafe_entries']):>8s} {_i(r['failsafe_regained']):>8s} "
            f"{_i(r['stale_events']):>5s} {_i(r['lockstep_timeouts']):>8s} "
            f"{_i(r['packets_dropped']):>7s} {'ok' if r['logs_readable'] else 'NO':>4s}")
    return lines


def _f(v, nd=4) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _i(v) -> str:
    return "-" if v is None else str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.tools.campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the fast part: the fuzz mix only")
    ap.add_argument("--n", type=int, default=None,
                    help=f"hostile datagrams per process (default {QUICK_N} quick, {FULL_N} full)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, metavar="FILE")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for logs (default: a temporary one, removed)")
    ap.add_argument("--no-probes", action="store_true")
    ap.add_argument("--no-link", action="store_true")
    ap.add_argument("--no-realtime", action="store_true",
                    help="leave out the real-time runs (speed 1 with delay, loaded CPU)")
    ap.add_argument("--realtime-delays", default=",".join(f"{d:g}" for d in REALTIME_DELAYS_MS),
                    metavar="MS,MS", help="link delays of the real-time runs (default "
                    "%(default)s)")
    ap.add_argument("--load", type=int, default=REALTIME_LOAD,
                    help="busy processes beside the real-time runs (default %(default)s)")
    ap.add_argument("--signing", action="store_true",
                    help="also run the signing attacks of tests/test_signing.py")
    ap.add_argument("--max-wall-s", type=float, default=600.0,
                    help="wall-time bound of each fuzz session")
    a = ap.parse_args(argv)
    n = a.n if a.n is not None else (QUICK_N if a.quick else FULL_N)
    if not 1 <= n <= 1_000_000:
        raise ConfigError(f"--n {n} is out of range [1, 1000000]")
    if not 1.0 <= a.max_wall_s <= 7200.0:
        raise ConfigError(f"--max-wall-s {a.max_wall_s} is out of range [1, 7200] s")
    try:
        delays = [float(x) for x in a.realtime_delays.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--realtime-delays {a.realtime_delays!r}: expected ms,ms,...") from None
    if not all(0.0 <= d <= 1000.0 for d in delays):
        raise ConfigError(f"--realtime-delays {a.realtime_delays}: each in [0, 1000] ms")
    if not 0 <= a.load <= 16:
        raise ConfigError(f"--load {a.load} is out of range [0, 16]")
    tmp = None
    if a.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="lpvftc-campaign-")
        out = Path(tmp.name)
    else:
        out = a.out
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {out}: cannot create ({exc.strerror})") from None
    try:
        t0 = time.monotonic()
        doc = {"mode": "quick" if a.quick else "full", "seed": a.seed, "n_per_process": n}
        doc["fuzz"] = run_fuzz(out, n, a.seed, probes=not a.quick and not a.no_probes,
                               max_wall_s=a.max_wall_s)
        if not a.quick and not a.no_link:
            doc["link"] = run_link(out, a.seed)
        if not a.quick and not a.no_realtime and delays:
            doc["load"] = a.load
            doc["realtime"] = run_realtime(out, a.seed, delays, a.load)
        if a.signing:
            doc["signing"] = run_signing()
        doc["wall_s"] = round(time.monotonic() - t0, 1)
        bad = [s for s in doc["fuzz"] if s["session"] == "mix" and any(failures(s).values())]
        doc["mix_clean"] = not bad
        print(format_table(doc))
        if a.json is not None:
            try:
                a.json.write_text(json.dumps(doc, indent=1) + "\n")
            except OSError as exc:
                raise ConfigError(f"--json {a.json}: cannot write ({exc.strerror})") from None
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0 if not bad else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ConfigError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        sys.exit(2)
