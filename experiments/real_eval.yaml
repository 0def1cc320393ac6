# The paper's real-world evaluation (section "REAL-WORLD EVALUATION"), run by the cell service in booked
# slots, not by `ablations sweep`: teacher and student alternate by epoch; each epoch starts from a scene
# reset and picks until the bin's graspable area is empty (98% background) or after five failures in a
# row; 16 deployment angles, argmax; success rates with 95% Wilson intervals; every pick is logged to
# MLflow and recorded with rerun. The paper measured about 6000 picks per model.
#   ablations cell book real_eval --models teacher=RUN_ID student=RUN_ID --picks 12000 --start ... --length 4h
# The booking gives the models (MLflow runs holding model/model.pt) and how many picks or epochs in all;
# a job stopped by the end of its slot or by a fault resumes in its owner's next slot.
name: real_eval
description: >
  Alternating teacher -> student epochs on the robot cell (or the pybullet cell behind the same hardware
  actor), resumable across slots, every pick logged and recorded.
scale: smoke
seeds: [0]
stages:
  real_eval:
    step: grasping.real_evaluation:evaluate_on_cell
    params: {max_consecutive_failures: 5, n_angles_deploy: 16, record: true}
    resources: {custom: {robot_cell: 1}}
