# The cpu preset's epochs, chosen by the instrument (issue 15: "choose the cpu preset by what the
# instrument shows"). The 2-epoch students were chosen on the proxy's word; paired picks later showed a
# student at 0.1 trained 8 epochs 5.6 points above its 2-epoch twin (student_epochs.yaml), which the
# proxy did not see. This file measures the curve in between and the teachers' side of it: students at
# 0.05, 0.1 and 1.0 at 2 (the preset), 4 (the paper's equal-epoch ratio: the student trains as many
# epochs as its teacher) and, at 0.1, 8 epochs; the all-labels teacher at 4 (the preset) and 8 epochs.
# Run at 49adaeb, when the preset was teachers 4 and students 2 epochs (its teachers, labels and 2- and
# 8-epoch students were then label_fraction_decisive.yaml's and student_epochs.yaml's trials by key).
# The preset it chose (teachers 8, students 4) is in grasping/learning/config.py and grasping/presets.py;
# this file pins every epoch count it measures, so it measures the same curve under any preset (its keys
# moved when the epochs were pinned: in an older runs dir it retrains). All on the same 1 000-state bank,
# so every model pairs state by state.
#   ablations sweep experiments/training_epochs.yaml
name: training_epochs
description: >
  Students at 0.05 / 0.1 / 1.0 of the labels trained 2, 4 and (at 0.1) 8 epochs, the all-labels teacher
  4 and 8 epochs, judged by paired simulated picks on the shared bank.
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
    grid: {label_fraction: [0.05, 0.1, 1.0]}
    params: {epochs: 4}
  teacher_long:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [1.0], epochs: [8]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {epochs: 2}
  student_4:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    grid: {epochs: [4]}
  student_long:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    grid: {epochs: [8]}
    exclude: [{label_fraction: 0.05}, {label_fraction: 1.0}]
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher, teacher_long, student, student_4, student_long]
    params:
      mode: bank
      models: [teacher, teacher_long, student, student_4, student_long]
      score_with_proxy: true
      pairs:
        - [student_4:label_fraction:0.05:epochs:4, student:label_fraction:0.05]
        - [student_4:label_fraction:0.1:epochs:4, student:label_fraction:0.1]
        - [student_4:label_fraction:1:epochs:4, student:label_fraction:1]
        - [student_long:label_fraction:0.1:epochs:8, student_4:label_fraction:0.1:epochs:4]
        - [teacher_long:label_fraction:1:epochs:8, teacher:label_fraction:1]
        - [student_4:label_fraction:0.05:epochs:4, teacher:label_fraction:0.05]
        - [student_4:label_fraction:0.1:epochs:4, teacher:label_fraction:0.1]
        - [student_4:label_fraction:1:epochs:4, teacher:label_fraction:1]
        - [student_4:label_fraction:0.1:epochs:4, teacher:label_fraction:1]
        - [student_4:label_fraction:0.1:epochs:4, teacher_long:label_fraction:1:epochs:8]
        - [student_long:label_fraction:0.1:epochs:8, teacher_long:label_fraction:1:epochs:8]
    resources: {cpus: 1, actors: auto}
summary: [teacher, teacher_long, student, student_4, student_long, judged]
