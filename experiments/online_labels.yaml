# Beyond the paper's text, from its released code: students whose pseudo-labels the teacher makes online,
# on every augmented training batch (K angles and the n-th of N grasps drawn per batch), against the
# offline students of angles_sampled.yaml (each scene labelled once before training, K angles drawn per
# scene). The variant the issue asks for where the angles study does not reproduce: with offline labels
# a scene keeps one draw of angles for all epochs; online it gets a new one every batch. Judged by paired
# picks on the shared 1 000-state bank; the offline students, labels and bank are reused from
# angles_sampled.yaml (same keys), so this file trains only the online students. The ends of the angles
# grid only (K = 1 and 64, where the angles finding stands or falls): on 2 cores an online student at K = 64
# labels 64 angles of every batch, and K = 16 as well would not fit one sitting beside the other studies.
#   ablations sweep experiments/online_labels.yaml
name: online_labels
description: >
  One teacher (all human labels); students at K = 1 and 64 angles sampled with offline labels (one
  labelling pass before training) and with the released code's online labels (the teacher labels each
  batch), judged by paired simulated picks on a bank of bin states and by the affordance proxy.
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
    params: {label_fraction: 1.0}
  label_sets:
    step: grasping.studies:label_sets
    needs: [data, teacher]
    params: {angle_counts: [1, 2, 4, 8, 16, 32, 64], top_n: 4}
    resources: {cpus: 2}
  pseudo_labels:
    step: grasping.studies:select_pseudo_labels
    needs: [data, label_sets]
    params: {top_n: 1}
    grid: {angles_sampled: [1, 64]}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  student_online:
    step: grasping.studies:train_student_online
    needs: [data, proxy, teacher]
    grid: {angles_sampled: [1, 64]}
    # both cores: at K = 64 the teacher scores 64 angles of every batch (6.6 s a step of 8 on one core here,
    # about 56 min an epoch)
    resources: {cpus: 2}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [student, student_online]
    params:
      mode: bank
      models: [student, student_online]
      score_with_proxy: true
      pairs:
        - [student_online:angles_sampled:1, student:angles_sampled:1]
        - [student_online:angles_sampled:64, student:angles_sampled:64]
        - [student_online:angles_sampled:64, student_online:angles_sampled:1]
        - [student:angles_sampled:64, student:angles_sampled:1]
    resources: {cpus: 1, actors: auto}
summary: [student, student_online, judged]
