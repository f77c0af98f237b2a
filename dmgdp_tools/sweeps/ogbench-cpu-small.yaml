# OGBench cube-single, singletask, on the play data `dmgdp ogbench-data cube-single-play-v0` regenerates
# (1000 episodes of 1001 steps, seed 0; in DMGDP_OGBENCH_DIR, default ~/.cache/dmgdp/ogbench). The
# project's serving form (the one-step student, K = 1) beside `dql`'s student and diffusion BC (K = 1,
# no critic to choose with). No tuning on OGBench for any of them: the students' beta are the ones
# chosen on halfcheetah (onestep-tuning-cpu-small), every other setting the defaults. Task 2 (OGBench's
# default task) first, then one seed of every task before the next seed (order: seeds); success per
# task from OGBench's own `info["success"]`, 20 episodes per evaluation.
#   dmgdp sweep ogbench-cpu-small --sequential     (one worker per free core; trials are claimed)
name: ogbench-cpu-small
datasets: [ogbench:cube-single-play-singletask-task2-v0, ogbench:cube-single-play-singletask-task1-v0,
           ogbench:cube-single-play-singletask-task3-v0, ogbench:cube-single-play-singletask-task4-v0,
           ogbench:cube-single-play-singletask-task5-v0]
seeds: [1, 2, 3]
order: seeds
steps: 50000
variants:
  dmgdp-onestep: {algo: dmgdp, actor: onestep, distill_weight: 1.0}
  dql-onestep: {algo: dql, actor: onestep, distill_weight: 3.0}
  bc: {algo: bc, candidates: 1}
set: {eval_every: 5000, eval_episodes: 20, checkpoint_every: 2000, log_every: 500}
cpus_per_trial: 1
max_concurrent: 2
