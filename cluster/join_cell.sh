#!/usr/bin/env bash
# Join the robot cell's computer to a running Ray cluster as the one node with the `robot_cell`
# resource: study stages that ask for `resources: {custom: {robot_cell: 1}}` run only here, one at a
# time. Run it on the cell's computer, inside the image (cluster/Dockerfile) or the project's venv:
#   cluster/join_cell.sh HEAD_HOST:6379
# The cluster launcher (ray.yaml) cannot create this node: it is a physical machine wired to the arm.
set -euo pipefail
address="${1:?usage: join_cell.sh HEAD_HOST:6379}"
# No GPU work is scheduled next to the robot; one CPU for the cell actor, the rest for its camera code.
exec ray start --address="$address" --resources='{"robot_cell": 1}' --num-gpus=0 --disable-usage-stats --block
