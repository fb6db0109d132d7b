# A Ray cluster of machines you already have (Ray's on-premise "local" provider), for the
# distributed stress test and RLlib training. Start it from your laptop with
#   ray up deploy/ray-cluster.yaml        (then: ray attach / ray submit / ray down)
# or skip the launcher and run the two `ray start` lines below by hand on each machine.
# Every node needs the same Python (>= 3.10) and the package with its ray extra; the setup
# commands install them into one virtual environment per node.
cluster_name: transfusor

provider:
  type: local
  head_ip: 10.0.0.10                 # the machine that runs the driver (stress test, RLlib learner)
  worker_ips: [10.0.0.11, 10.0.0.12] # machines that run episodes / EnvRunners

auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/id_ed25519

min_workers: 2
max_workers: 2

# Copies this checkout to every node; the package is installed from it (no network download of
# weights: the shipped checkpoints travel inside the package).
file_mounts:
  /home/ubuntu/transfusor-env: .

setup_commands:
  - python3 -m venv ~/transfusor-venv
  # The CPU build of torch first: an open range with no torch installed pulls a CUDA build.
  - ~/transfusor-venv/bin/pip install torch==2.13.0
  - ~/transfusor-venv/bin/pip install '/home/ubuntu/transfusor-env[ray]'

head_start_ray_commands:
  - ~/transfusor-venv/bin/ray stop
  - ~/transfusor-venv/bin/ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ~/transfusor-venv/bin/ray stop
  - ~/transfusor-venv/bin/ray start --address=$RAY_HEAD_IP:6379
