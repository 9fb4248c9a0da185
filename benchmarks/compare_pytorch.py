"""Speed of our stereo part against the same network in PyTorch, measured in one invocation.

    pip install -e '.[benchmark]'      # torch (CPU) for this script only
    python benchmarks/compare_pytorch.py --config configs/default.py --height 256 --width 512 \
        --rounds 5 --json benchmarks/results/compare_pytorch_default.json

Two worker processes hold the compiled programs: one JAX (our `StereoDiffuer`, the stereo
part alone, as `model_cost.py` times it) and one PyTorch (`torch_stereo.StereoPart`, the
same layers and FLOPs in PyTorch's own kernels, channels-last by default). The parent
alternates them, JAX then PyTorch, for the forward and then for the training step (the
loss of the initial maps and every parameter gradient), `--rounds` times; each turn is the
median of `--repeats` calls. While one worker runs the other waits on a pipe, so they never
compete for the cores. The ratio of a round is PyTorch time / JAX time (> 1: JAX faster);
the result is the median ratio over rounds with its min and max. On a shared host only such
same-run ratios mean anything.

  --check      copy the JAX weights into the PyTorch model and compare the two forwards
               (inference mode, running BatchNorm statistics) before timing
  --profile    also write a per-op-family profile of one forward and one training step of
               each framework (JAX: the XLA:CPU thunk trace joined with the compiled HLO's
               module paths; PyTorch: torch.profiler's per-operator self time)
  --small_step the small config's training step at its crop (batch 2, 128 x 256) instead

Threads: both frameworks use every core (`torch.set_num_threads(os.cpu_count())`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

_HERE = os.path.dirname(os.path.abspath(__file__))
_REPO = os.path.dirname(_HERE)


# ----------------------------------------------------------------------------- workers


def _jax_worker(args):
    if _REPO not in sys.path:
        sys.path.insert(0, _REPO)
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from stereodiff_jax.config import load_config, model_config
    from stereodiff_jax.train.losses import stereodiffuer_loss, training_valid_mask
    from stereodiff_jax.models.stereodiffuer import StereoDiffuer, init_model_variables

    impl, impl2d = os.environ.get(_IMPL_ENV, args.impl), os.environ.get(_CONV2D_ENV, "xla")
    cfg = dataclasses.replace(model_config(load_config(args.config)), conv3d_impl=impl,
                              conv2d_impl=impl2d)
    B, H, W = args.batch, args.height, args.width
    variables = init_model_variables(cfg, jax.random.PRNGKey(0), H, W, B)
    model = StereoDiffuer(cfg)
    rng = np.random.default_rng(1)
    left = jnp.asarray(rng.uniform(-1, 1, (B, H, W, 3)).astype(np.float32))
    right = jnp.asarray(rng.uniform(-1, 1, (B, H, W, 3)).astype(np.float32))
    gt = jnp.full((B, H, W), cfg.max_disp / 3.0)

    def fwd(v, l, r):
        return model.apply(v, l, r, train=False).disp_init[-1]

    def step(v, l, r):
        def loss(p):
            out, _ = model.apply({"params": p, "batch_stats": v.get("batch_stats", {})}, l, r,
                                 train=True, mutable=["batch_stats"])
            valid = training_valid_mask(gt, cfg.max_disp)
            zero = jnp.zeros((0,) + gt.shape)
            w = (0.5, 0.7, 1.0)[3 - cfg.scales:]
            return stereodiffuer_loss(out.disp_init, zero, gt, valid, refine_scales=(),
                                      weights=w)[0]
        return jax.grad(loss)(v["params"])

    progs = {}
    from stereodiff_jax.runtime import host_memory

    info = {"framework": "jax", "jax": jax.__version__, "impl": impl, "conv2d_impl": impl2d,
            "malloc_settings": dict(host_memory.applied)}
    for name, fn in (("forward", fwd), ("train_step", step)):
        t = time.perf_counter()
        compiled = jax.jit(fn).lower(variables, left, right).compile()
        info[f"{name}_compile_s"] = time.perf_counter() - t
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        info[f"{name}_gflops"] = float(ca.get("flops", float("nan"))) / 1e9
        progs[name] = compiled
        jax.block_until_ready(compiled(variables, left, right))

    def run(name):
        jax.block_until_ready(progs[name](variables, left, right))

    def check():
        flat = {col: {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(x)
                      for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]}
                for col, tree in variables.items()}
        out = np.asarray(progs["forward"](variables, left, right))
        # Training mode too (batch statistics): with random weights the running-average
        # forward can saturate the softmax, where agreement says little.
        tr = model.apply(variables, left, right, train=True, mutable=["batch_stats"])[0]
        return {"variables": flat, "left": np.asarray(left), "right": np.asarray(right),
                "disp": out, "disp_train": np.asarray(tr.disp_init)}

    def profile(out_dir):
        return _jax_profile(progs, (variables, left, right), out_dir)

    _serve(info, run, check, profile, args.settle)


def _torch_worker(args):
    import numpy as np
    import torch

    sys.path.insert(0, _HERE)
    if _REPO not in sys.path:
        sys.path.insert(0, _REPO)
    from stereodiff_jax.config import load_config, model_config
    from torch_stereo import StereoPart, load_flax_variables, stereo_loss

    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    cfg = model_config(load_config(args.config))
    B, H, W = args.batch, args.height, args.width
    cl = args.torch_layout == "channels_last"
    model = StereoPart(cfg, channels_last=cl)
    rng = np.random.default_rng(1)
    left = torch.from_numpy(rng.uniform(-1, 1, (B, H, W, 3)).astype(np.float32)).permute(0, 3, 1, 2)
    right = torch.from_numpy(rng.uniform(-1, 1, (B, H, W, 3)).astype(np.float32)).permute(0, 3, 1, 2)
    left, right = left.contiguous(), right.contiguous()
    gt = torch.full((B, H, W), cfg.max_disp / 3.0)
    K = cfg.scales

    def fwd():
        model.eval()
        with torch.no_grad():
            return model(left, right, heads=[K - 1])[-1]

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        loss = stereo_loss(model(left, right), gt, cfg.max_disp)
        loss.backward()
        return loss

    progs = {"forward": fwd, "train_step": step}
    from stereodiff_jax.runtime import host_memory

    info = {"framework": "torch", "torch": torch.__version__, "layout": args.torch_layout,
            "malloc_settings": dict(host_memory.applied),
            "threads": torch.get_num_threads()}
    for name in progs:  # warm-up (oneDNN primitive creation)
        t = time.perf_counter()
        progs[name]()
        info[f"{name}_warmup_s"] = time.perf_counter() - t

    def run(name):
        progs[name]()

    def check(payload):
        n = load_flax_variables(model, payload["variables"])
        lt = torch.from_numpy(payload["left"]).permute(0, 3, 1, 2).contiguous()
        rt = torch.from_numpy(payload["right"]).permute(0, 3, 1, 2).contiguous()
        model.eval()
        with torch.no_grad():
            d = model(lt, rt, heads=[K - 1])[-1].numpy()
            model.train()
            dt = model(lt, rt).numpy()  # all scales, batch statistics
        out = {"tensors_copied": n}
        for name, ours, ref in (("inference", d, payload["disp"]),
                                ("training_mode", dt, payload["disp_train"])):
            out[name] = {"max_abs_diff_px": float(np.abs(ours - ref).max()),
                         "mean_abs_diff_px": float(np.abs(ours - ref).mean()),
                         "reference_mean_px": float(ref.mean()),
                         "reference_std_px": float(ref.std())}
        return out

    def profile(out_dir):
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as tprofile

        res = {}
        for name, fn in progs.items():
            with tprofile(activities=[ProfilerActivity.CPU]) as prof:
                t = time.perf_counter()
                fn()
                wall = time.perf_counter() - t
            rows = []
            for e in prof.key_averages():
                if e.self_cpu_time_total > 0:
                    rows.append({"op": e.key, "calls": e.count,
                                 "self_s": e.self_cpu_time_total / 1e6})
            rows.sort(key=lambda r: -r["self_s"])
            res[name] = {"wall_s": wall, "ops": rows[:25]}
        return res

    _serve(info, run, check, profile, args.settle)


def _serve(info, run, check, profile, settle=1.0):
    """The worker loop: one JSON request per stdin line, one JSON reply per stdout line."""
    import pickle

    out = sys.stdout
    sys.stdout = sys.stderr  # library prints must not corrupt the protocol
    out.write(json.dumps({"ready": info}) + "\n")
    out.flush()
    for line in sys.stdin:
        req = json.loads(line)
        op = req["op"]
        if op == "time":
            ts = []
            for _ in range(req["repeats"]):
                t = time.perf_counter()
                run(req["program"])
                ts.append(time.perf_counter() - t)
            reply = {"times": ts}
        elif op == "check_dump":
            with open(req["path"], "wb") as f:
                pickle.dump(check(), f)
            reply = {"ok": True}
        elif op == "check_load":
            with open(req["path"], "rb") as f:
                reply = check(pickle.load(f))
        elif op == "profile":
            reply = profile(req["dir"])
        elif op == "quit":
            break
        else:
            reply = {"error": f"unknown op {op}"}
        time.sleep(settle)  # let spinning worker threads go idle before another worker runs
        out.write(json.dumps(reply) + "\n")
        out.flush()


# ----------------------------------------------------------------------------- JAX profile


def _hlo_index(hlo_text: str):
    """instruction name -> (opcode, op_name metadata, called computation) and
    computation name -> its instruction lines."""
    import re

    inst, comps, cur = {}, {}, None
    head = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
    # The type is one shape or a tuple of them (multi-output custom calls, fusions).
    line_re = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (?:\([^=]*?\)|[^ ]+) ([\w\-]+)\(")
    for line in hlo_text.splitlines():
        m = head.match(line)
        if m and "=" not in line.split("{")[0]:
            cur = m.group(1)
            comps[cur] = []
            continue
        m = line_re.match(line)
        if not m:
            continue
        name, opcode = m.group(1), m.group(2)
        target = re.search(r'custom_call_target="([^"]*)"', line)
        if opcode == "custom-call" and target:  # the oneDNN extension's calls, by target
            opcode = f"custom-call:{target.group(1)}"
        meta = re.search(r'op_name="([^"]*)"', line)
        calls = re.search(r"calls=%?([\w.\-]+)", line)
        inst[name] = (opcode, meta.group(1) if meta else "", calls.group(1) if calls else None)
        if cur is not None:
            comps[cur].append(name)
    return inst, comps


def _family(name: str, inst, comps) -> str:
    """The op family of one executed thunk, from its HLO instruction (and fused body)."""
    if name not in inst:
        return "other (runtime)"
    opcode, meta, calls = inst[name]
    body = [inst[n] for n in comps.get(calls, [])] if calls else []
    ops = {o for o, _, _ in body} | {opcode}
    metas = [m for _, m, _ in body if m] + [meta]
    core = next((m for o, m, _ in body if o in ("convolution", "dot") and m), meta)
    bwd = " [backward]" if any("transpose(" in m for m in metas) else ""
    native = {o.split(":", 1)[1] for o in ops if o.startswith("custom-call:SdConv")}
    if native:  # the transposed convs' forward runs the backward-data primitive
        pas = "backward" if any("Backward" in t for t in native) else "forward"
        return f"oneDNN {'2-D' if '/features/' in meta else '3-D'} convs ({pas} primitives)"
    if "convolution" in ops or ("dot" in ops and "/gamma" in core):
        if "/features/" in core:
            return "2-D convs (feature extractor)" + bwd
        if "/head1/" in core:
            return "3-D conv, 1-channel cost head" + bwd
        if "/conv5/" in core or "/conv6/" in core:
            return "3-D transposed convs (phase form)" + bwd
        if "/redir" in core:
            return "3-D 1x1x1 convs (redirects)" + bwd
        if "/hourglass/conv1/" in core or "/hourglass/conv3/" in core:
            return "3-D stride-2 convs" + bwd
        if "/gamma" in core:
            return "3-D stride-1 convs (depth-stacked 2-D)" + bwd
        return "other convs / dots" + bwd
    if "dot" in ops:
        return "other dots" + bwd
    if any(("/norm/" in m or "_norm/" in m or "/bn/" in m or "/gn/" in m) for m in metas):
        return "normalisation" + bwd
    if ops & {"copy", "transpose"} or "transpose" in name or "copy" in name:
        return "transposes / copies" + bwd
    if any(("dynamic_slice" in m or "/pad" in m) for m in metas) and not any(
            "/gamma" in m for m in metas):
        return "cost-volume build" + bwd
    if any(("softmax" in m or "reduce_max" in m or "exp" in m) for m in metas) and not bwd:
        return "softmax / soft-argmin" + bwd
    if "/gamma" in meta or any("/gamma" in m for m in metas):
        return "elementwise in the 3-D stacks (ReLU, adds, pads)" + bwd
    if "/features/" in meta or any("/features/" in m for m in metas):
        return "elementwise in the feature extractor" + bwd
    return "other elementwise / reductions" + bwd


def _jax_profile(progs, args, out_dir):
    import glob
    import gzip

    import jax

    res = {}
    for name, compiled in progs.items():
        inst, comps = _hlo_index(compiled.as_text())
        d = os.path.join(out_dir, f"jax_{name}")
        with jax.profiler.trace(d, create_perfetto_trace=True):
            t = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            wall = time.perf_counter() - t
        path = sorted(glob.glob(os.path.join(d, "**", "perfetto_trace.json.gz"), recursive=True))[-1]
        with gzip.open(path) as f:
            trace = json.load(f)
        events = trace["traceEvents"] if isinstance(trace, dict) else trace
        fam, total = {}, 0.0
        for e in events:
            if e.get("ph") != "X" or e["name"] not in inst:
                continue
            sec = e.get("dur", 0.0) / 1e6
            f_ = _family(e["name"], inst, comps)
            fam[f_] = fam.get(f_, 0.0) + sec
            total += sec
        rows = sorted(({"family": k, "thunk_s": v} for k, v in fam.items()),
                      key=lambda r: -r["thunk_s"])
        # XLA:CPU's Eigen convolutions (the package default, xla_flags.py) emit no trace
        # events: the wall time the traced thunks do not cover is mostly theirs.
        rows.append({"family": "not in the trace (Eigen convolutions, runtime)",
                     "thunk_s": max(wall - total, 0.0)})
        rows.sort(key=lambda r: -r["thunk_s"])
        res[name] = {"wall_s": wall, "thunk_s_total": total, "families": rows}
    return res


# ----------------------------------------------------------------------------- parent


# JAX worker environments (--jax_variants): the package's XLA:CPU defaults ("package"),
# without them ("ynnpack"), or with the convolutions on oneDNN (stereodiff_jax/runtime/onednn.py,
# pip install -e '.[onednn]'): all of them ("onednn": conv3d_impl and conv2d_impl) or the
# 3-D ones only ("onednn3d"); "onednn_glibc" is "onednn" without the package's malloc
# settings (stereodiff_jax/runtime/host_memory.py), on glibc's defaults. _IMPL_ENV overrides --impl.
_IMPL_ENV, _CONV2D_ENV = "STEREODIFF_BENCH_IMPL", "STEREODIFF_BENCH_CONV2D"
_MALLOC_ENV = "STEREODIFF_MALLOC_DEFAULTS"
JAX_VARIANTS = {"package": {}, "ynnpack": {"STEREODIFF_XLA_DEFAULTS": "0"},
                "onednn": {_IMPL_ENV: "onednn", _CONV2D_ENV: "onednn"},
                "onednn3d": {_IMPL_ENV: "onednn"},
                "onednn_glibc": {_IMPL_ENV: "onednn", _CONV2D_ENV: "onednn", _MALLOC_ENV: "0"}}


class _Worker:
    def __init__(self, python, kind, args, env=None):
        cmd = [python, os.path.abspath(__file__), "--worker", kind] + _worker_argv(args)
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, cwd=_REPO, env={**os.environ, **(env or {})})
        self.info = self._read()["ready"]

    def _read(self):
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.proc.args[3]} exited (rc {self.proc.wait()}); "
                               f"see its stderr above")
        return json.loads(line)

    def ask(self, **req):
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self):
        try:
            self.proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass
        self.proc.wait(timeout=60)


def _worker_argv(args):
    return ["--config", args.config, "--height", str(args.height), "--width", str(args.width),
            "--batch", str(args.batch), "--impl", args.impl, "--torch_layout", args.torch_layout,
            "--settle", str(args.settle)]


def _stats(xs):
    import statistics

    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "values": xs}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/default.py")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--small_step", action="store_true",
                    help="the small config's training crop: configs/small.py, batch 2, 128 x 256")
    ap.add_argument("--impl", default="fast", help="our conv3d_impl (fast | lax | onednn)")
    ap.add_argument("--torch_layout", default="channels_last", choices=("channels_last", "default"))
    ap.add_argument("--torch_malloc", default="glibc", choices=("glibc", "package"),
                    help="PyTorch worker's malloc: glibc's defaults, or the package's settings "
                         "(stereodiff_jax/runtime/host_memory.py)")
    ap.add_argument("--rounds", type=int, default=5, help="alternations of JAX and PyTorch")
    ap.add_argument("--repeats", type=int, default=3, help="calls per turn (median taken)")
    ap.add_argument("--programs", default="forward,train_step")
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--settle", type=float, default=2.0,
                    help="seconds a worker sleeps after each turn before replying, so its "
                         "thread pools stop spinning before the next worker runs")
    ap.add_argument("--profile", default=None, metavar="DIR")
    ap.add_argument("--jax_variants", default="package",
                    help=f"comma list of JAX worker settings, each timed in every round: "
                         f"{sorted(JAX_VARIANTS)} (ynnpack: without the package's XLA:CPU "
                         f"flags, stereodiff_jax/runtime/xla_flags.py)")
    ap.add_argument("--torch_python", default=sys.executable,
                    help="the Python that has torch (default: this one)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--worker", choices=("jax", "torch"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.small_step:
        args.config, args.batch, args.height, args.width = "configs/small.py", 2, 128, 256
    if args.worker == "jax":
        return _jax_worker(args)
    if args.worker == "torch":
        return _torch_worker(args)

    report = {"config": args.config, "batch": args.batch, "height": args.height,
              "width": args.width, "rounds": args.rounds, "repeats": args.repeats,
              "cpu_count": os.cpu_count()}

    def save():
        if args.json:
            os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
            with open(args.json, "w") as f:
                json.dump(report, f, indent=2)

    print(f"starting workers ({args.config}, batch {args.batch}, {args.height} x {args.width})",
          flush=True)
    variants = [v for v in args.jax_variants.split(",") if v]
    unknown = set(variants) - set(JAX_VARIANTS)
    if unknown:
        raise SystemExit(f"--jax_variants: unknown {sorted(unknown)}")
    # One JAX worker at a time: an idle second JAX process (its retained heap) slowed the
    # running one's training step two-fold here. PyTorch's worker stays for all variants.
    # PyTorch runs on glibc's malloc defaults, as its users run it, unless --torch_malloc
    # package gives it our settings too (its worker imports stereodiff_jax for the config).
    tw = _Worker(args.torch_python, "torch", args,
                 {_MALLOC_ENV: "1" if args.torch_malloc == "package" else "0"})
    report["torch"], report["jax"] = tw.info, {}
    programs = [p for p in args.programs.split(",") if p]
    times = {p: {"torch": []} for p in programs}
    jws = {}
    try:
        for vi, v in enumerate(variants):
            jw = _Worker(sys.executable, "jax", args, JAX_VARIANTS[v])
            jws[v] = jw
            report["jax"][v] = jw.info
            if args.check and vi == 0:
                import tempfile

                with tempfile.TemporaryDirectory() as td:
                    p = os.path.join(td, "check.pkl")
                    jw.ask(op="check_dump", path=p)
                    report["check"] = tw.ask(op="check_load", path=p)
                print(f"check (JAX weights in PyTorch, same inputs): {report['check']}",
                      flush=True)
                save()
            for p in programs:
                times[p][f"jax_{v}"], times[p][f"ratio_{v}"] = [], []
            for r in range(args.rounds):
                for p in programs:
                    tj = _stats(jw.ask(op="time", program=p, repeats=args.repeats)["times"])["median"]
                    tt = _stats(tw.ask(op="time", program=p, repeats=args.repeats)["times"])["median"]
                    times[p]["torch"].append(tt)
                    times[p][f"jax_{v}"].append(tj)
                    times[p][f"ratio_{v}"].append(tt / tj)
                    print(f"[{v}] round {r + 1}/{args.rounds} {p:10s}: JAX {tj:7.3f} s  PyTorch "
                          f"{tt:7.3f} s  PyTorch/JAX {tt / tj:4.2f}", flush=True)
                report["results"] = {p: {k: _stats(x) for k, x in d.items()}
                                     for p, d in times.items()}
                save()
            if args.profile and vi == 0:
                os.makedirs(args.profile, exist_ok=True)
                report["profile"] = {"jax": jw.ask(op="profile", dir=os.path.abspath(args.profile)),
                                     "torch": tw.ask(op="profile", dir=os.path.abspath(args.profile))}
                save()
            if vi < len(variants) - 1:
                jw.close()
        for p, d in report["results"].items():
            g = report["jax"][variants[0]].get(f"{p}_gflops", float("nan"))
            report["results"][p]["gflops"] = g
            parts = [f"PyTorch {d['torch']['median']:.3f} s ({g / d['torch']['median']:.0f} GFLOP/s)"]
            for v in variants:
                rr = d[f"ratio_{v}"]
                parts.append(f"JAX[{v}] {d[f'jax_{v}']['median']:.3f} s "
                             f"({g / d[f'jax_{v}']['median']:.0f} GFLOP/s), PyTorch/JAX median "
                             f"{rr['median']:.2f} (min {rr['min']:.2f}, max {rr['max']:.2f})")
            print(f"{p}: " + "; ".join(parts))
        if args.profile:
            for fw, prof in report["profile"].items():
                for p, d in prof.items():
                    print(f"\n{fw} {p}: wall {d['wall_s']:.3f} s")
                    for row in d.get("families", d.get("ops", []))[:14]:
                        label = row.get("family", row.get("op"))
                        sec = row.get("thunk_s", row.get("self_s"))
                        print(f"  {sec:8.3f} s  {label}")
        save()
    finally:
        for w in jws.values():
            if w.proc.poll() is None:
                w.close()
        tw.close()
    return report


if __name__ == "__main__":
    from stereodiff_jax.runtime import configure_cpu

    configure_cpu()  # the package's XLA:CPU and malloc settings, before JAX starts
    main()
