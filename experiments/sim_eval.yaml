# Teacher vs student judged by picks in the pybullet cell (the paper's table "simulation-results":
# 25 000 picks per model), both trained with 20% of the human labels, where the paper saw the largest
# proxy gap. Two designs of one instrument:
#   evaluate  the paper's protocol: episodes that clear the bin until empty (98% background) or five
#             failures in a row, 16 angles, argmax; every model on the same episode seeds; Wilson and
#             episode-bootstrap intervals.
#   paired    every model picks once from each of 1 000 banked bin states: a paired difference with
#             Newcombe's interval, exact McNemar, discordant counts and the smallest detectable difference.
# Both shard their picks over a pool of pybullet actors, one per CPU of the cluster (resources.actors:
# auto; a number caps it), the same study file on a laptop and on a 64-CPU cluster.
#   ablations sweep experiments/sim_eval.yaml
#   ablations sweep experiments/sim_eval.yaml --scale paper
name: sim_eval
description: >
  Teacher (20% of the labels) and its student, judged by simulated picks: 25 000 picks each in the
  paper's episodes, and paired single picks on a bank of 1 000 bin states.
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
  bank:
    step: grasping.studies:bank_states
    # the states before every third pick of the human-like oracle's bin-clearing episodes
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  paired:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student, proxy, bank]
    # score_with_proxy: also ask the affordance proxy about every pick (how well does the judge of the
    # other studies agree with simulated outcomes?)
    params: {mode: bank, models: [teacher, student], score_with_proxy: true}
    resources: {cpus: 1, actors: auto}
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student, proxy]
    params: {mode: episodes, picks: 25000, models: [teacher, student], record_episodes: 2, score_with_proxy: true}
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, paired, evaluate]
