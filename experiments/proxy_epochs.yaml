# The proxy trained longer: at cpu scale it trains 4 epochs, and its validation balanced accuracy was still
# rising at the last of them (0.485, 0.587, 0.590, 0.598 on this machine's dataset), far below the paper's
# 0.80 and the issue's 0.70 on the policies' own picks. A proxy of 16 epochs on the same data judges the
# same picks: replicate 0's teachers at 0.1 and 1.0 and its student at 0.1 (label_fraction_decisive.yaml's
# trials by key) pick once from each of the 1 000 banked states, as they did there (training and picking
# are deterministic: the picks are the same), now scored by the longer proxy. Only the proxy and the
# judging run; `python benchmarks/proxy_judge.py proxy_epochs` reads its balanced accuracy on those picks.
# The studies' own proxy is not replaced: every teacher is judged by it each epoch, so a new proxy would
# retrain every model of every study.
#   ablations sweep experiments/proxy_epochs.yaml
name: proxy_epochs
description: >
  The affordance proxy trained 16 epochs instead of 4, judging the picks of replicate 0's teachers at
  0.1 and 1.0 and its student at 0.1 on the shared bank (the simulated outcomes are the ground truth).
scale: cpu
seeds: [0]
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 2000, n_robot: 3000}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  proxy_long:
    step: grasping.studies:train_affordance
    needs: [data]
    params: {epochs: 16}
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [0.1, 1.0]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
    exclude: [{label_fraction: 1.0}]
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: {proxy: proxy_long, bank: bank}
    gather: [teacher, student]
    params:
      mode: bank
      models: [teacher, student]
      score_with_proxy: true
      pairs:
        - [student:label_fraction:0.1, teacher:label_fraction:0.1]
        - [student:label_fraction:0.1, teacher:label_fraction:1]
    resources: {cpus: 1, actors: auto}
summary: [proxy, proxy_long, judged]
