# Another replicate of the label fractions where label_fraction.yaml's verdicts stand or fall on one seed:
# 0.05 and 0.1 (student above teacher, the only resolved gains) and 1.0 (the student level with or below
# its teacher, and the 10-fold pair 0.1/1.0 that did not reproduce). Each replicate draws another labelled
# subset and another initialisation for the teacher, and its student follows; the dataset, the proxy and
# the bank of bin states are the label-fraction study's, reused (a new `seed` would recollect them).
# Replicate 0 is label_fraction.yaml. Judged, like it, by paired picks on the bank.
#   ablations sweep experiments/label_fraction_replicates.yaml
#   ablations runs label_fraction_replicates
name: label_fraction_replicates
description: >
  Replicate 1 of the teacher/student pair at label fractions 0.05, 0.1 and 1.0, on the dataset,
  proxy and bank of the label-fraction study; judged by paired simulated picks on the bank and by the
  affordance proxy.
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
    grid: {label_fraction: [0.05, 0.1, 1.0], replicate: [1]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  maps:
    step: grasping.studies:affordance_maps
    needs: [data, teacher, student]
    # each student's and its teacher's maps on the same validation scenes (the entropy-drop verdict)
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher, student]
    params:
      mode: bank
      models: [teacher, student]
      score_with_proxy: true
      pairs:
        - [student:label_fraction:0.05:replicate:1, teacher:label_fraction:0.05:replicate:1]
        - [student:label_fraction:0.1:replicate:1, teacher:label_fraction:0.1:replicate:1]
        - [student:label_fraction:1:replicate:1, teacher:label_fraction:1:replicate:1]
        - [student:label_fraction:0.1:replicate:1, teacher:label_fraction:1:replicate:1]
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, maps, judged]
