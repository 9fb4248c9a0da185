"""Where one training step's time goes, by module of the network and by direction.

Compiles the config's jitted training step (as the training loop runs it: one device, the
state donated) on one batch cropped from the config's own training source, times it, then
traces one call with the JAX profiler and sums the XLA:CPU thunks' time by the top-level
Flax module their HLO instruction came from (features, the regularisers, SAP, the
cross-attention, the U-Net, ...), forward and backward apart, plus the optimiser and EMA
update. Thread-seconds are summed over XLA's threads; the wall time during which any thunk, and any
oneDNN convolution, was running is given beside them.

    python benchmarks/step_profile.py --config configs/small_natural.py \
        --out benchmarks/results/step_profile_demo

`--variant NAME:FIELD=VALUE[,FIELD=VALUE]` (repeatable; a tuple value keeps its commas:
`--variant unet4:model.unet_mults=(1,2,4,4)`) adds programs built with those config
overrides; every program is compiled first, then they are timed in alternating rounds, so
their ratios come from one process.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _REPO)
sys.path.insert(0, os.path.join(_REPO, "benchmarks"))


def _module_of(meta: str) -> str:
    """The top-level module of an instruction's op_name ("unet", "gamma2", ...), "glue" for
    the network's own ops outside any submodule, '' when it is not in the network."""
    m = re.search(r"StereoDiffuer(?:\.\w+)?\)+/(.*)", meta)
    if not m:
        return ""
    parts = [p for p in m.group(1).split("/") if not p.startswith("jit(")]
    return parts[0] if len(parts) > 1 else "glue (the network's ops between its modules)"


def _row_of(name, inst, comps) -> str:
    if name not in inst:
        return "runtime (untraced)"
    opcode, meta, calls = inst[name]
    body = [inst[n] for n in comps.get(calls, [])] if calls else []
    metas = [m for _, m, _ in body if m] + ([meta] if meta else [])
    mods = [_module_of(m) for m in metas]
    mods = [m for m in mods if m]
    bwd = any("transpose(" in m for m in metas)
    if mods:
        mod = statistics.mode(mods)
        return f"{mod} ({'backward' if bwd else 'forward'})"
    if any(("adam" in m or "ema" in m or "apply_gradients" in m or "tree_map" in m) for m in metas):
        return "optimiser + EMA"
    if any("loss" in m or "smooth_l1" in m for m in metas):
        return "loss" + (" (backward)" if bwd else "")
    return "outside the network (optimiser, EMA, loss, metrics)" + (" (backward)" if bwd else "")


def build(config, overrides):
    import jax
    import numpy as np

    from stereodiff_jax.config import apply_overrides, parse_overrides, parse_run
    from stereodiff_jax.data import pipeline
    from stereodiff_jax.train import loop as loop_lib
    from stereodiff_jax.train import step as step_lib

    c = config.copy_and_resolve_references()
    apply_overrides(c, parse_overrides([f"{k}={v}" for k, v in overrides.items()]))
    run = parse_run(c)
    lp = run.loop
    source = loop_lib.build_source(c, "train")
    rng = np.random.default_rng(0)
    crops = [pipeline.random_crop(source[i], lp.crop_size, rng) for i in range(lp.batch_size)]
    batch = {k: np.stack([s[k] for s in crops]) for k in pipeline.TRAIN_KEYS}
    state = step_lib.create_train_state(run, jax.random.PRNGKey(0))
    step_fn = step_lib.jit_train_step(run.step)
    key = jax.random.PRNGKey(1)
    t = time.perf_counter()
    compiled = step_fn.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t
    return {"compiled": compiled, "state": state, "batch": batch, "key": key,
            "compile_s": compile_s}


def profile(prog, out_dir):
    import glob
    import gzip

    import jax
    from compare_pytorch import _hlo_index

    inst, comps = _hlo_index(prog["compiled"].as_text())
    with jax.profiler.trace(out_dir, create_perfetto_trace=True):
        t = time.perf_counter()
        prog["state"], m = prog["compiled"](prog["state"], prog["batch"], prog["key"])
        jax.block_until_ready(m)
        wall = time.perf_counter() - t
    path = sorted(glob.glob(os.path.join(out_dir, "**", "perfetto_trace.json.gz"), recursive=True))[-1]
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    rows, total, thunks, spans = {}, 0.0, {}, {"any": [], "onednn": []}
    for e in events:
        if e.get("ph") != "X" or e["name"] not in inst:
            continue
        sec = e.get("dur", 0.0) / 1e6
        r = _row_of(e["name"], inst, comps)
        rows[r] = rows.get(r, 0.0) + sec
        total += sec
        thunks[e["name"]] = thunks.get(e["name"], 0.0) + sec
        span = (e["ts"] / 1e6, e["ts"] / 1e6 + sec)
        spans["any"].append(span)
        if inst[e["name"]][0].startswith("custom-call:SdConv"):
            spans["onednn"].append(span)
    top = []
    for name, sec in sorted(thunks.items(), key=lambda kv: -kv[1])[:40]:
        opcode, meta, calls = inst[name]
        body = [inst[n] for n in comps.get(calls, [])] if calls else []
        core = next((m for o, m, _ in body if m and o in ("convolution", "dot", "reduce")),
                    next((m for _, m, _ in body if m), meta))
        top.append({"thunk": name, "s": sec, "opcode": opcode, "row": _row_of(name, inst, comps),
                    "op_name": core})
    return {"wall_s": wall, "thread_s": total,
            "busy_s": {k: _union(v) for k, v in spans.items()},
            "rows": dict(sorted(rows.items(), key=lambda kv: -kv[1])), "top_thunks": top}


def _union(spans) -> float:
    """Seconds covered by at least one of the (start, end) spans."""
    out, end = 0.0, None
    for a, b in sorted(spans):
        if end is None or a > end:
            out, end = out + (b - a), b
        elif b > end:
            out, end = out + (b - end), b
    return out


def _top_level_split(fields: str) -> list:
    """"a=1,b=(1, 2)" -> ["a=1", "b=(1, 2)"]: commas inside brackets belong to a value."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(fields):
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(fields[start:i])
            start = i + 1
    return parts + [fields[start:]]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=os.path.join(_REPO, "configs", "small_natural.py"))
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:FIELD=VALUE,...")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    import jax

    from stereodiff_jax.config import load_config

    config = load_config(args.config)
    variants = {"base": {}}
    for v in args.variant:
        name, _, fields = v.partition(":")
        variants[name] = dict(f.split("=", 1) for f in _top_level_split(fields) if f)
    progs = {}
    for name, ov in variants.items():
        progs[name] = build(config, ov)
        print(f"{name}: compiled in {progs[name]['compile_s']:.1f} s", flush=True)
        for _ in range(2):  # warm-up calls
            progs[name]["state"], m = progs[name]["compiled"](
                progs[name]["state"], progs[name]["batch"], progs[name]["key"])
            jax.block_until_ready(m)
    times = {n: [] for n in progs}
    for r in range(args.rounds):
        for name, p in progs.items():
            t = time.perf_counter()
            p["state"], m = p["compiled"](p["state"], p["batch"], p["key"])
            jax.block_until_ready(m)
            times[name].append(time.perf_counter() - t)
        print(f"round {r}: " + ", ".join(f"{n} {ts[-1]:.3f}" for n, ts in times.items()), flush=True)
    report = {"config": args.config, "backend": jax.default_backend(), "variants": variants,
              "compile_s": {n: p["compile_s"] for n, p in progs.items()},
              "step_s": {n: {"median": statistics.median(ts), "min": min(ts), "max": max(ts)}
                         for n, ts in times.items()}}
    import tempfile

    with tempfile.TemporaryDirectory(prefix="step_profile_") as trace_dir:  # 30+ MB of trace
        report["profile"] = profile(progs["base"], trace_dir)
    lines = ["# One training step, by module\n",
             f"`python benchmarks/step_profile.py --config {os.path.relpath(args.config, _REPO)}"
             + "".join(f" --variant {v}" for v in args.variant) + f" --rounds {args.rounds}` "
             f"({report['backend']}).\n",
             "| program | compile (s) | step median (s) | min-max | / base |",
             "|---|---:|---:|---|---:|"]
    b = report["step_s"]["base"]["median"]
    for n, s in report["step_s"].items():
        lines.append(f"| {n} | {report['compile_s'][n]:.1f} | {s['median']:.3f} | "
                     f"{s['min']:.3f}-{s['max']:.3f} | {s['median'] / b:.2f} |")
    prof = report["profile"]
    busy = prof["busy_s"]
    lines += ["", f"Profile of one base step: {prof['wall_s']:.3f} s wall; XLA's threads ran "
              f"thunks for {prof['thread_s']:.3f} thread-seconds, at least one thunk was running "
              f"for {busy['any']:.3f} s and a oneDNN convolution (each on every core through its "
              f"OpenMP threads, which the trace does not show) for {busy['onednn']:.3f} s. "
              "Thread-seconds by the top-level module of the thunks' instructions:", "",
              "| part | thread-s | share |", "|---|---:|---:|"]
    for r, s in prof["rows"].items():
        lines.append(f"| {r} | {s:.3f} | {100 * s / prof['thread_s']:.1f} % |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args.out:
        from _common import write_outputs

        write_outputs(args.out, report, md)


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()
    main()
