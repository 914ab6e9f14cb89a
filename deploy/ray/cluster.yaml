# A Ray cluster of your own machines for mintrl actors (Ray's "local" node provider: no cloud).
#   ray up deploy/ray/cluster.yaml          (run from the repository root; see deploy/ray/README.md)
# Ray places the actor processes and restarts them; their data goes straight to the learner over
# Zenoh. The learner is not part of the cluster (run it with `docker compose up learner evaluator`
# or `python -m services.learner` on the GPU machine).
cluster_name: mintrl-actors

provider:
  type: local
  head_ip: 10.0.0.10                       # the machine that runs the Ray head (no actors on it)
  worker_ips: [10.0.0.11, 10.0.0.12]       # machines that run actors (one CPU per actor)

auth:
  ssh_user: ubuntu                         # a user that can ssh to every machine above
  # ssh_private_key: ~/.ssh/id_ed25519

max_workers: 2                             # = len(worker_ips)

# Copied to every node before setup: this checkout, and the cluster's auth token
# (create it once with `ray get-auth-token --generate`; Ray's token authentication).
file_mounts:
  "~/mintrl": "."
  "~/.ray/auth_token": "~/.ray/auth_token"
rsync_exclude: [".venv", "runs", ".git", "**/__pycache__", "*.egg-info", ".hypothesis", "certs"]

# The same Python on every node: mintrl with its Ray extra (no torch; the actors do not use it).
# Ray must be the same version on every node and in the driver: pinned here (the version
# tests/test_ray.py last ran with), so a worker added later does not get a newer one.
setup_commands:
  - python3 -m venv ~/mintrl-venv
  - ~/mintrl-venv/bin/pip install --quiet --upgrade pip
  - ~/mintrl-venv/bin/pip install --quiet "$HOME/mintrl[ray]" "ray==2.61.0"

head_start_ray_commands:
  - ~/mintrl-venv/bin/ray stop
  - >-
    RAY_AUTH_MODE=token ~/mintrl-venv/bin/ray start --head --port=6379 --num-cpus=0
    --include-dashboard=false --disable-usage-stats
    --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ~/mintrl-venv/bin/ray stop
  - RAY_AUTH_MODE=token ~/mintrl-venv/bin/ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
