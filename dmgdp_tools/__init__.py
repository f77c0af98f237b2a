"""The `dmgdp` command and what stands behind it: the closed loop over DDS, the rosbag2 recorder,
dataset collection, the benchmarks, sweeps and reports. Torch-free at import; each command imports the
learner or the exporter only when it needs them."""
