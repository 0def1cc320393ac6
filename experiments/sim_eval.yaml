# Teacher vs student judged by picks in the pybullet cell (the paper's table "simulation-results":
# 25 000 picks per model at paper scale), both trained with 20% of the human labels, where the paper saw
# the largest proxy gap. Epochs clear the bin until empty (98% background) or five failures in a row.
#   ablations sweep experiments/sim_eval.yaml                      (2 000 picks per model at cpu scale)
#   ablations sweep experiments/sim_eval.yaml --scale paper        (raise picks to 25000 in the file)
name: sim_eval
description: >
  Teacher (20% of the labels) and its student, each judged by simulated picks on the same scene
  sequence, 16 angles, argmax, 95% Wilson intervals; the first episodes recorded for rerun.
scale: cpu
seeds: [0]
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 2000, n_robot: 3000}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    params: {label_fraction: 0.2}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student, proxy]
    # score_with_proxy: also ask the affordance proxy about every executed pick (beyond the paper:
    # how well does the proxy that scores the other studies agree with simulated outcomes?)
    params: {picks: 2000, models: [teacher, student], record_episodes: 2, score_with_proxy: true}
summary: [teacher, student, evaluate]
