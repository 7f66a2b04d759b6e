# hydra-ray-launcher on a Ray instance started on this machine, loopback only, with no dashboard
# (RAY_USAGE_STATS_ENABLED=0 and RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 are set by recipes/train.py unless they are set; the
# second keeps the instance on 127.0.0.1: docs/scale.md). Every run of the sweep is one Ray task of
# one CPU, so num_cpus runs go at a time:
#   python recipes/train.py -m hydra/launcher=ray_local hydra.launcher.ray.init.num_cpus=2 seed=0,1
defaults:
  - ray

ray:
  init:
    address: local           # always a new local instance, never an existing cluster
    num_cpus: 2
    include_dashboard: false
    _node_ip_address: 127.0.0.1
    configure_logging: false
  remote:
    num_cpus: 1
