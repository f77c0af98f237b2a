"""`dmgdp`: train, evaluate, export and serve DMGDP policies (`dmgdp COMMAND --help` for each).

Serving commands (eval MODEL.onnx, closed-loop, collect --model, bench inference|ros|closed-loop|ood)
run without torch; training commands (train, eval CHECKPOINT, export, toy, sweep, report,
upgrade-checkpoint, stamp-bounds, calibrate-ood, bench train-step) need the [train] extra."""

from __future__ import annotations

import argparse
import json
import sys

from .config import ACTOR_UPDATES, ALGORITHMS, PRECISIONS

# Each command imports what it needs inside its function: the CLI itself loads no torch, Gymnasium,
# ROS or Ray, so a robot install (no torch) runs the serving commands and `--help` is instant.


def _renamed(*old_names: str):
    """An argparse action that also answers to a flag's old names, with a warning, so that scripts
    written against an older CLI keep running."""
    class Renamed(argparse._StoreAction):
        def __call__(self, parser, namespace, values, option_string=None):
            if option_string in old_names:
                print(f"dmgdp: warning: {option_string} is now {self.option_strings[0]}; the old name will go",
                      file=sys.stderr)
            super().__call__(parser, namespace, values, option_string)
    return Renamed


class _JsonAlias(argparse.Action):
    """--json, from when closed-loop printed its JSON line only on request: it always does now."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=argparse.SUPPRESS)

    def __call__(self, parser, namespace, values, option_string=None):
        print("dmgdp: warning: --json is not needed: the JSON line is always printed last", file=sys.stderr)


def _train(args: argparse.Namespace) -> int:
    from .config import TrainConfig, parse_overrides
    from .train import Trainer

    overrides = parse_overrides(args.set)
    overrides.update({k: v for k, v in (("steps", args.steps), ("seed", args.seed), ("device", args.device),
                                        ("eval_every", args.eval_every), ("eval_episodes", args.eval_episodes))
                      if v is not None})
    config = TrainConfig.for_task(args.dataset, args.algo, **overrides)
    result = Trainer(config, args.out, resume=args.resume).run()
    print(json.dumps({"out": args.out, **result}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from .rollout import evaluate_model

    if args.checkpoint.endswith(".onnx"):
        result = evaluate_model(args.checkpoint, args.episodes, args.seed, args.env, args.max_episode_steps,
                                args.expect_sha256).summary()
    else:
        from .evaluate import evaluate_checkpoint  # torch: the [train] extra

        result = evaluate_checkpoint(args.checkpoint, args.episodes, args.candidates, args.seed, args.env,
                                     args.max_episode_steps, args.sampler).summary()
        if args.sample_fit:
            from .evaluate import sample_fit

            result["sample_fit"] = fit = sample_fit(args.checkpoint, seed=args.seed, sampler=args.sampler)
            print(f"samples vs data actions ({fit['sampler']} sampler, {fit['states']} states): mean squared "
                  f"distance {fit['mse_to_data_action']:.4f}, marginal W1 {fit['wasserstein1_marginal_mean']:.4f}, "
                  f"saturated {fit['saturated_fraction']:.3f} (data {fit['data_saturated_fraction']:.3f})")
    score = result.get("normalized_score_mean")
    print(f"return {result['return_mean']:.1f} +- {result['return_std']:.1f} over {args.episodes} episodes"
          + (f", normalised score {score:.1f} +- {result['normalized_score_std']:.1f}" if score is not None else ""))
    print(json.dumps(result))
    return 0


def _toy(args: argparse.Namespace) -> int:
    from .toy import run_toy

    summary = run_toy(args.out, steps=args.steps, seed=args.seed)
    print(f"{'policy':<12} {'high-reward':>12} {'mean reward':>12} {'off-support':>12} {'centre cover':>12}")
    for name, f in summary["figures"].items():
        print(f"{name:<12} {f['high_reward_fraction']:>12.3f} {f['mean_reward']:>12.3f} "
              f"{f['off_support_fraction']:>12.3f} {f['center_coverage']:>12.3f}")
    print(f"wrote {args.out}/figure1.png and {args.out}/figure1.json")
    print(json.dumps(summary["figures"]))
    return 0


def _export(args: argparse.Namespace) -> int:
    from export.onnx_export import export_checkpoint

    joints = [j.strip() for j in args.action_joint_names.split(",")] if args.action_joint_names else None
    report = export_checkpoint(args.checkpoint, args.out, candidates=args.candidates, verify=args.verify,
                               action_joint_names=joints, calibrate_ood=args.calibrate_ood)
    diff = report.get("max_abs_action_diff")
    print(f"wrote {args.out}: {report['nodes']} nodes, K = {args.candidates}"
          + (f", verified against torch: max |action diff| = {diff:.2e}" if diff is not None else ""))
    print(json.dumps(report))
    return 0


def _quantize(args: argparse.Namespace) -> int:
    from export.quantize import quantize_model

    r = quantize_model(args.model, args.out, episodes=args.episodes, seed=args.seed, tolerance=args.tolerance,
                       critic=args.critic, check=not args.skip_check)
    print(f"int8 against fp32 on the same inputs: max |action diff| {r['max_abs_action_diff']:.3g}, "
          f"mean {r['mean_abs_action_diff']:.3g} (action units)")
    if "passed" in r:
        print(f"closed loop, {r['episodes']} episodes from seed {r['seed']}: {r['measure']} {r['score']:.2f} "
              f"(fp32 {r['fp32_score']:.2f}), within {r['tolerance']}")
    print(f"wrote {r['out']}: {r['nodes']} nodes, sha256 {r['sha256']}")
    print(json.dumps(r))
    return 0


def _stamp_bounds(args: argparse.Namespace) -> int:
    from export.onnx_export import stamp_observation_bounds

    r = stamp_observation_bounds(args.model)
    print(f"wrote observation bounds into {r['model']} (sha256 {r['sha256']})")
    print(json.dumps(r))
    return 0


def _calibrate_ood(args: argparse.Namespace) -> int:
    from export.onnx_export import calibrate_ood_score

    r = calibrate_ood_score(args.model, args.out)
    q = r["ood_quantiles"]
    terms = "D's, the state's and the step's" if r["ood_calibration"]["pair_score"] else "the state's and the step's (no D)"
    print(f"wrote {r['out']} (sha256 {r['sha256']}): ood_score = the smallest tail of {terms}, the distances to the "
          f"nearest of {r['ood_calibration']['centres']} training samples; as served on training pairs "
          f"q01 {q['q01']:.4g} (the threshold), q50 {q['q50']:.4g}")
    print(json.dumps(r))
    return 0


def _upgrade_checkpoint(args: argparse.Namespace) -> int:
    from .checkpoint import upgrade_checkpoint

    print(f"warning: {args.checkpoint} is unpickled in full to convert it, which runs any code it holds; "
          "convert only files you made yourself", file=sys.stderr)
    print(f"wrote {upgrade_checkpoint(args.checkpoint, args.out)} (checkpoint format 2, reads with weights_only=True)")
    return 0


def _bench_train_step(args: argparse.Namespace) -> int:
    from .bench import bench_settings, bench_train_step, print_bench

    precisions = PRECISIONS if args.precision == "both" else (args.precision,)
    updates = ACTOR_UPDATES if args.actor_update == "both" else (args.actor_update,)
    compiles = {"off": (False,), "on": (True,), "both": (False, True)}[args.compile]
    overrides = {} if args.policy_delay is None else {"policy_delay": args.policy_delay}
    print_bench(bench_train_step(args.algo, args.obs_dim, args.act_dim, args.batch, args.steps,
                                 device=args.device, threads=args.threads,
                                 settings=bench_settings(precisions, updates, compiles), profile=args.profile,
                                 **overrides))
    return 0


def _bench_inference(args: argparse.Namespace) -> int:
    from .bench_inference import bench_inference, profile_ops

    if args.profile:
        r = profile_ops(args.model[0])
        print(f"{r['model']}: {r['calls']} calls with onnxruntime's profiler on (it slows them): call p50 "
              f"{r['run_p50_us']:.0f} us, in kernels {r['kernel_us']:.0f} us")
        print(f"{'operator':<18} {'nodes':>6} {'us/call':>9} {'share':>6}")
        for name, op in r["ops"].items():
            print(f"{name:<18} {op['nodes']:>6.0f} {op['us']:>9.1f} {op['us'] / r['kernel_us']:>6.1%}")
        print(json.dumps(r))
        return 0
    first, *others = args.model
    r = bench_inference(first, args.checkpoint, args.iters, others=others)
    print("batch 1, one thread" + (", the models in alternating rounds" if others else ""))
    for m in r["models"]:
        print(f"{m['model']} (K = {m['candidates']}, {m['precision']}): onnxruntime p50 {m['onnx_p50_us']:.1f} us, "
              f"p99 {m['onnx_p99_us']:.1f} us per action" + (f", {m['speedup_vs_first']:.2f}x the first" if others else ""))
    if "torch_p50_us" in r:
        print(f"torch eager: p50 {r['torch_p50_us']:.1f} us, p99 {r['torch_p99_us']:.1f} us per action")
        print(f"speedup {r['speedup']:.1f}x")
    print(json.dumps(r))
    return 0


def _bench_ood(args: argparse.Namespace) -> int:
    from .ood import bench_ood, print_bench_ood

    print_bench_ood(bench_ood(args.model, args.episodes, args.seed, args.env))
    return 0


def _bench_ros(args: argparse.Namespace) -> int:
    if args.robots:
        from .bench_fleet import bench_fleet, print_bench_fleet

        print_bench_fleet(bench_fleet(args.model, args.robots, args.rate_hz, args.seconds, args.fleet_threads))
        return 0
    from .bench_ros import bench_ros, print_bench_ros

    print_bench_ros(bench_ros(args.model, args.requests, args.timer_hz, args.timer_cycles))
    return 0


def _closed_loop(args: argparse.Namespace) -> int:
    from .closed_loop import print_summary, run_closed_loop

    result = run_closed_loop(args.model, args.env, args.episodes, args.mode, args.seed, args.max_episode_steps,
                             args.action_timeout, args.log_dir, args.rate_hz, args.record, args.expect_sha256,
                             args.record_bag, args.robots, args.bridges)
    summary = result.summary()
    print_summary(summary)
    print(json.dumps(summary))
    return 0 if summary["ok"] else 1


def _bench_closed_loop(args: argparse.Namespace) -> int:
    from .closed_loop import ClosedLoopError, bench_closed_loop, print_bench_closed_loop

    try:
        result = bench_closed_loop(args.model, args.env, args.episodes, args.realtime_episodes, args.rate_hz)
    except ClosedLoopError as exc:
        print(f"dmgdp bench closed-loop: {exc}", file=sys.stderr)
        return 1
    print_bench_closed_loop(result)
    return 0


def _combine_datasets(args: argparse.Namespace) -> int:
    from .collect import combine

    summary = combine(args.dataset_id, args.sources, args.root)
    print(f"combined {summary['dataset_id']}: {summary['transitions']} transitions in {summary['episodes']} episodes "
          "from " + ", ".join(f"{s['dataset_id']} ({s['transitions']}, return {s['return_mean']:.1f})" for s in summary["sources"]))
    print(json.dumps(summary))
    return 0


def _print_dataset_summary(verb: str, summary: dict, source: str) -> int:
    """A new dataset's one line (collect, bag2minari), then its summary as JSON."""
    score = summary.get("normalized_score_mean")
    print(f"{verb} {summary['dataset_id']}: {summary['transitions']} transitions in {summary['episodes']} episodes "
          f"of {source}, return {summary['return_mean']:.1f}"
          + (f", normalised score {score:.1f}" if score is not None else ""))
    print(json.dumps(summary))
    return 0


def _bag2minari(args: argparse.Namespace) -> int:
    from .bag import bag_to_minari

    summary = bag_to_minari(args.bag, args.dataset_id, args.env, args.topic, args.root)
    return _print_dataset_summary("wrote", summary, summary["env_id"])


def _collect(args: argparse.Namespace) -> int:
    from .collect import collect

    summary = collect(args.env, args.dataset_id, args.transitions, args.model, args.seed, args.root,
                      args.max_episode_steps, args.controller, args.noise)
    return _print_dataset_summary("recorded", summary, summary["policy"])


def _sweep(args: argparse.Namespace) -> int:
    from .data import DatasetError
    from .sweep import SweepConfig, run_sweep

    config = SweepConfig.load(args.config)
    out = args.out or f"runs/sweeps/{config.name}"
    if args.status:
        return _sweep_status(config, out)
    print(f"sweep {config.name}: {len(config.trials())} trials into {out}"
          + (" one after another, without Ray" if args.sequential else f" on {args.address}" if args.address
             else " on a local Ray"))
    try:
        result = run_sweep(config, out, args.address, args.resume, command=" ".join(["dmgdp", *sys.argv[1:]]),
                           sequential=args.sequential)
    except DatasetError as exc:
        print(f"dmgdp sweep: {exc}", file=sys.stderr)
        return 2
    print(f"{result['trials']} trials, {result['failed']} failed; report: dmgdp report {out}")
    print(json.dumps(result))
    return 0 if result["failed"] == 0 else 1


def _sweep_status(config, out: str) -> int:
    from .sweep import sweep_status

    rows = sweep_status(config, out)
    for r in rows:
        pace = f"{r['steps_per_s']:5.1f} steps/s" if r["steps_per_s"] is not None else " " * 13
        eta = f"  {r['eta_s'] / 60:5.1f} min left" if r["eta_s"] is not None else ""
        score = f"  score {r['score']:5.1f} at {r['eval_step']}" if r["score"] is not None else ""
        print(f"{r['trial']:60} {r['state']:8} {r['step']:>7}/{r['steps']}  {pace}{eta}{score}")
    counts = {s: sum(r["state"] == s for r in rows) for s in ("done", "training", "stopped", "waiting")}
    print(", ".join(f"{n} {s}" for s, n in counts.items()) + f" of {len(rows)} trials in {out}")
    print(json.dumps({"sweep_dir": out, **counts, "trials": rows}))
    return 0


def _report(args: argparse.Namespace) -> int:
    from .report import write_report

    notes = open(args.notes).read().strip() + "\n" if args.notes else ""
    result = write_report(args.sweep_dir, args.title, preamble=notes, out_dir=args.out)
    print(f"wrote {result['report']} ({result['rows']} datasets x {len(result['columns'])} columns, "
          f"{len(result['plots'])} plots)")
    print(json.dumps(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .sweep import shipped_sweeps

    parser = argparse.ArgumentParser(prog="dmgdp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train offline on a Minari dataset")
    p.add_argument("--dataset", required=True, help="Minari id (in MINARI_DATASETS_PATH) or dataset folder")
    p.add_argument("--algo", default="dmgdp", choices=sorted(ALGORITHMS))
    p.add_argument("--steps", type=int, help="gradient steps (default: the config's)")
    p.add_argument("--run-dir", "--out", dest="out", required=True, action=_renamed("--out"),
                   help="run folder (checkpoint.pt, metrics.csv, tb/, PNG)")
    p.add_argument("--seed", type=int)
    p.add_argument("--device", help="cpu, cuda, cuda:1 ...")
    p.add_argument("--eval-every", type=int, help="steps between evaluations (0: none)")
    p.add_argument("--eval-episodes", type=int)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any TrainConfig field, e.g. --set lam=2.0 (repeatable)")
    p.set_defaults(func=_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint (torch) or an exported .onnx model (its runtime)")
    p.add_argument("checkpoint", help="checkpoint.pt, or model.onnx (K and noise as exported; seeded by --seed)")
    p.add_argument("--max-episode-steps", type=int, help="time limit (default: the training data's)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--candidates", type=int, default=50,
                   help="checkpoints: K sampled actions, softmax over min-Q (1: one sample); models use their own K")
    p.add_argument("--seed", type=int, default=0, help="policy noise seed; episode k resets with seed + k")
    p.add_argument("--env", help="override the environment id stored in the checkpoint")
    p.add_argument("--sampler", choices=("literal", "posterior"),
                   help="swap the reverse step of a checkpoint's diffusion actor (same weights)")
    p.add_argument("--expect-sha256", help=".onnx models: refuse the file unless it has this sha256")
    p.add_argument("--sample-fit", action="store_true",
                   help="checkpoints: also how far K = 1 samples fall from the data's actions")
    p.set_defaults(func=_eval)

    p = sub.add_parser("toy", help="the paper's Figure 1 task: train dmgdp, dql, td3bc-gan; PNG + JSON")
    p.add_argument("--out-dir", "--out", dest="out", default="runs/toy", action=_renamed("--out"),
                   help="folder for figure1.png and figure1.json")
    p.add_argument("--steps", type=int, default=3000, help="gradient steps per algorithm")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_toy)

    p = sub.add_parser("export", help="export a checkpoint to ONNX, the reverse chain unrolled")
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True, help="the .onnx file to write (atomically)")
    p.add_argument("--candidates", type=int, default=50,
                   help="K sampled actions, argmax over min-Q in the graph (the same default as eval)")
    p.add_argument("--verify", action="store_true", help="compare with torch first (max |diff| <= 1e-5)")
    p.add_argument("--no-ood-calibration", dest="calibrate_ood", action="store_false",
                   help="serve D itself as the OOD score, without the state's and the step's distances "
                        "and the tails (export/ood_calibration.py)")
    p.add_argument("--action-joint-names", metavar="J1,J2,..",
                   help="the robot joint each action commands, in action order (default: the simulator's "
                        "actuated joints); a node that names its joints must name these")
    p.set_defaults(func=_export)

    p = sub.add_parser("quantize", help="an exported fp32 model -> static int8 (calibrated on its training data), "
                       "written only if its closed-loop score is within --tolerance of the fp32 model's")
    p.add_argument("model", help="the fp32 .onnx model (its dataset must match the sha256 in its metadata)")
    p.add_argument("--out", required=True, help="the int8 .onnx file to write (atomically)")
    p.add_argument("--episodes", type=int, default=10, help="closed-loop episodes of each model")
    p.add_argument("--seed", type=int, default=0, help="episode k resets with seed + k, for both models")
    p.add_argument("--skip-check", action="store_true", help="write the int8 model without the closed-loop check")
    p.add_argument("--tolerance", type=float, default=1.0, help="largest normalised-score gap that passes")
    p.add_argument("--critic", action="store_true", help="quantize the critics too (faster; their error moves the "
                   "choice among the K candidates)")
    p.set_defaults(func=_quantize)

    p = sub.add_parser("stamp-bounds", help="write the training data's observation bounds into a model exported "
                       "before they existed (its dataset must match the sha256 in its metadata)")
    p.add_argument("model")
    p.set_defaults(func=_stamp_bounds)

    p = sub.add_parser("calibrate-ood", help="calibrate the OOD score of a model exported without it: D, the "
                       "state's and the step's distances to the training data as tail probabilities "
                       "(export/ood_calibration.py), and its threshold; its dataset must match the sha256 in its "
                       "metadata")
    p.add_argument("model")
    p.add_argument("--out", help="write here instead of replacing the model (atomically)")
    p.set_defaults(func=_calibrate_ood)

    p = sub.add_parser("upgrade-checkpoint", help="convert a format-1 checkpoint (pickled numpy state) to the "
                       "safe format 2; it unpickles the file, so only for files you trust")
    p.add_argument("checkpoint")
    p.add_argument("--out", help="write here instead of replacing the file (atomically)")
    p.set_defaults(func=_upgrade_checkpoint)

    p = sub.add_parser("collect", help="record a Minari dataset from an ONNX model or random actions")
    p.add_argument("--env", required=True, help="Gymnasium env id, e.g. Hopper-v5")
    p.add_argument("--dataset-id", required=True, help="Minari id, e.g. mine/hopper/expert-v0")
    p.add_argument("--transitions", "--steps", dest="transitions", type=int, required=True, action=_renamed("--steps"),
                   help="at least this many transitions (whole episodes)")
    p.add_argument("--model", help="exported .onnx policy (default: uniform random actions)")
    p.add_argument("--controller", choices=["model", "waypoint"], default="model",
                   help="model: --model or random actions; waypoint: PointMaze's planner + PD expert (D4RL maze2d)")
    p.add_argument("--noise", type=float, default=0.5, help="waypoint: std of the Gaussian action noise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-episode-steps", type=int)
    p.add_argument("--root", help="datasets folder (default: MINARI_DATASETS_PATH)")
    p.set_defaults(func=_collect)

    p = sub.add_parser("combine-datasets", help="one Minari dataset from the episodes of several (a mixture)")
    p.add_argument("--dataset-id", required=True, help="Minari id of the new dataset")
    p.add_argument("sources", nargs="+", help="Minari ids of the datasets to combine (same environment)")
    p.add_argument("--root", help="datasets folder (default: MINARI_DATASETS_PATH)")
    p.set_defaults(func=_combine_datasets)

    p = sub.add_parser("closed-loop", help="policy node + MuJoCo bridge as two processes over ROS 2 topics")
    p.add_argument("--model", required=True, help="exported .onnx policy")
    p.add_argument("--env", help="Gymnasium env id (default: the model's)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--seed", type=int, default=0, help="policy noise seed; episode k resets with seed + k")
    p.add_argument("--max-episode-steps", type=int, help="time limit (default: the training data's)")
    p.add_argument("--action-timeout", type=float, default=5.0, help="lockstep: seconds before an episode fails")
    p.add_argument("--log-dir", help="node logs and episodes.jsonl (default: a temporary folder)")
    p.add_argument("--rate-hz", type=float, help="realtime: steps/s (default: the env's control rate)")
    p.add_argument("--record", help="render episode 0 offscreen into this .mp4 or .gif")
    p.add_argument("--json", action=_JsonAlias)
    p.add_argument("--expect-sha256", help="refuse the model unless the file has this sha256 (the node's model_sha256)")
    p.add_argument("--robots", type=int, default=1,
                   help="one policy node serving N simulated robots as a fleet (robot i: /robot<i>, seed + i)")
    p.add_argument("--bridges", choices=["one", "per-robot"], default="one",
                   help="--robots: one bridge process stepping every robot (default), or a process per robot")
    p.add_argument("--record-bag", metavar="DIR",
                   help="record a rosbag2 (MCAP) of observations, actions, the bridge's transitions, /clock and "
                        "the node's policy_info into DIR (for dmgdp bag2minari)")
    p.set_defaults(func=_closed_loop)

    p = sub.add_parser("bag2minari", help="a closed-loop recording (closed-loop --record-bag) into a Minari dataset")
    p.add_argument("bag", help="the rosbag2 directory")
    p.add_argument("--dataset-id", required=True, help="Minari id of the new dataset")
    p.add_argument("--env", help="Gymnasium env id (default: the one the bag names)")
    p.add_argument("--topic", help="the transition topic (default: the one the bag names)")
    p.add_argument("--root", help="datasets folder (default: MINARI_DATASETS_PATH)")
    p.set_defaults(func=_bag2minari)

    p = sub.add_parser("sweep", help="a grid of training runs on Ray Tune (local, or a cluster with --address)")
    p.add_argument("config", help=f"sweep YAML, or a shipped name: {', '.join(shipped_sweeps())}")
    p.add_argument("--address", help="Ray cluster: auto, or ray://host:port (default: start a local Ray)")
    p.add_argument("--resume", action="store_true", help="continue a sweep whose driver was stopped or killed")
    p.add_argument("--sequential", action="store_true",
                   help="run the trials one after another in this process, without Ray (finished ones are skipped)")
    p.add_argument("--status", action="store_true",
                   help="instead: each trial's state (done, training, stopped, waiting), step, pace, time left and "
                        "last evaluation, read from the sweep folder while workers train")
    p.add_argument("--sweep-dir", "--out", dest="out", action=_renamed("--out"),
                   help="sweep folder (default: runs/sweeps/NAME)")
    p.set_defaults(func=_sweep)

    p = sub.add_parser("report", help="Markdown + CSV table and plots from a sweep folder")
    p.add_argument("sweep_dir")
    p.add_argument("--title")
    p.add_argument("--out-dir", "--out", dest="out", action=_renamed("--out"),
                   help="folder for report.md, report.csv and the plots (default: SWEEP_DIR)")
    p.add_argument("--notes", help="a Markdown file printed under the title (what to read into the numbers)")
    p.set_defaults(func=_report)

    bench = sub.add_parser("bench", help="benchmarks (last line: one JSON object)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    p = bsub.add_parser("train-step", help="gradient steps per second on synthetic data")
    p.add_argument("--algo", default="dmgdp", choices=sorted(ALGORITHMS))
    p.add_argument("--obs-dim", type=int, default=17)
    p.add_argument("--act-dim", type=int, default=6)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=200, help="timed gradient steps per precision")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--precision", default="both", choices=[*PRECISIONS, "both"],
                   help="both: fp32 and bf16 autocast in alternating rounds of one run (default)")
    p.add_argument("--actor-update", default="chain", choices=[*ACTOR_UPDATES, "both"],
                   help="chain (default), edp (one-step action estimate), or both, crossed with --precision")
    p.add_argument("--compile", default="off", choices=["off", "on", "both"],
                   help="TrainConfig.compile: torch.compile over the update's reverse chains (warm-up excluded)")
    p.add_argument("--policy-delay", type=int, default=None, help="override TrainConfig.policy_delay")
    p.add_argument("--profile", action="store_true", help="also print where a step's time goes, by op group")
    p.set_defaults(func=_bench_train_step)
    p = bsub.add_parser("inference", help="per-action latency of an exported model vs torch eager")
    p.add_argument("--model", required=True, action="append",
                   help="repeat to time several models (precisions, K) in alternating rounds")
    p.add_argument("--profile", action="store_true", help="instead: where the first model's time goes, per "
                   "operator type (onnxruntime's profiler)")
    p.add_argument("--checkpoint", help="also time torch eager on the checkpoint the model was exported from "
                   "(its sha256 must match the model's metadata; needs the [train] extra)")
    p.add_argument("--iters", type=int, default=2000)
    p.set_defaults(func=_bench_inference)
    p = bsub.add_parser("ood", help="the model's OOD score as a detector over closed-loop steps: AUROC against "
                        "noise, random-action states and shuffled pairs; false alarms of its threshold")
    p.add_argument("--model", required=True)
    p.add_argument("--episodes", type=int, default=3, help="closed-loop episodes (and random-action ones)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env", help="override the environment id stored in the model")
    p.set_defaults(func=_bench_ood)
    p = bsub.add_parser("ros", help="policy node round trip over DDS vs an rclpy echo node; timer jitter")
    p.add_argument("--model", required=True)
    p.add_argument("--requests", type=int, default=2000)
    p.add_argument("--timer-hz", type=float, default=500.0)
    p.add_argument("--timer-cycles", type=int, default=10_000)
    p.add_argument("--robots", type=int, help="instead: one fleet node serving N robots vs N single-robot nodes")
    p.add_argument("--rate-hz", type=float, default=50.0, help="--robots: each robot's observation rate")
    p.add_argument("--seconds", type=float, default=5.0, help="--robots: how long each set-up runs at --rate-hz")
    p.add_argument("--fleet-threads", type=int, default=1, help="--robots: the fleet node's onnxruntime threads")
    p.set_defaults(func=_bench_ros)
    p = bsub.add_parser("closed-loop", help="lockstep steps/s over topics vs in-process; realtime missed steps")
    p.add_argument("--model", required=True)
    p.add_argument("--env")
    p.add_argument("--episodes", type=int, default=3, help="lockstep and in-process episodes")
    p.add_argument("--realtime-episodes", type=int, default=10)
    p.add_argument("--rate-hz", type=float, help="realtime rate (default: the env's control rate)")
    p.set_defaults(func=_bench_closed_loop)
    return parser


# Which extra provides a module a command needs (a robot install has [ros,sim] and no torch).
EXTRAS = {"torch": "train", "ray": "train", "tensorboard": "train", "onnx": "train", "tqdm": "train",
          "matplotlib": "train", "yaml": "train", "gymnasium": "sim", "minari": "sim", "mujoco": "sim",
          "imageio": "sim", "rosbags": "sim", "gymnasium_robotics": "sim", "rclpy": "ros"}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ModuleNotFoundError as exc:
        # A robot install has no torch: serving commands never import it, training ones say what they need.
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(f"dmgdp {args.command}: needs the [{extra}] extra ({exc.name} is not installed): "
              f"pip install 'dmgdp[{extra}]'", file=sys.stderr)
        return 2
    except (ValueError, FileExistsError) as exc:  # every dmgdp error (dataset, checkpoint, model, export) is a ValueError
        print(f"dmgdp {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
