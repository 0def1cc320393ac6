# The affordance proxy refit with the trained policies' own picks (issue 15's one untried lever for the
# judge): every stage of paper_epochs.yaml as it is there (its trials reused by key), then `refit`: the proxy
# trained again, at the preset's epochs, on the dataset's training picks and the six judged models' picks
# from half of the bank's clusters (labeller episodes), and both the refit and the original proxy scored
# on the picks from the other half. The target at cpu scale: balanced accuracy >= 0.70 on the policies'
# picks (the original: 0.54-0.62). About 15 min after paper_epochs (1 000 states re-rendered, the proxy
# trained on about 1.5 times its data).
#   ablations sweep experiments/proxy_policy_picks.yaml
name: proxy_policy_picks
description: >
  The proxy refit on the dataset and the policies' picks from half the bank's bins, against the original
  proxy on the picks from the other half.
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
    grid: {label_fraction: [1.0]}
  teacher_long:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [0.1, 1.0], epochs: [30]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  pseudo_labels_long:
    step: grasping.studies:pseudo_label
    needs: {data: data, teacher: teacher_long}
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  student_long:
    step: grasping.studies:train_student
    needs: {data: data, proxy: proxy, teacher: teacher_long, pseudo_labels: pseudo_labels_long}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher, teacher_long, student, student_long]
    params:
      mode: bank
      models: [teacher, teacher_long, student, student_long]
      score_with_proxy: true
      pairs:
        # the 10-fold claim with both teachers at the paper's length
        - [student_long:label_fraction:0.1:epochs:30, teacher_long:label_fraction:1:epochs:30]
        # student above teacher at 1.0, the teacher at the paper's length
        - [student_long:label_fraction:1:epochs:30, teacher_long:label_fraction:1:epochs:30]
        # what 30 epochs give the all-labels teacher and its student over the preset's 8
        - [teacher_long:label_fraction:1:epochs:30, teacher:label_fraction:1]
        - [student_long:label_fraction:1:epochs:30, student:label_fraction:1]
    resources: {cpus: 1, actors: auto}
  refit:
    step: grasping.studies:refit_affordance
    needs: [data, proxy, bank, judged]
    params: {holdout: 0.5}
summary: [proxy, judged, refit]
