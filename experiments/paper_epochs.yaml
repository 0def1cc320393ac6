# Both sides of the 10-fold claim at the paper's length: the teachers at 0.1 and at 1.0 of the labels
# trained 30 epochs (the paper's; the cpu preset trains 8 with a floor of 300 steps), their 16-angle labels
# and 4-epoch students, judged on the shared bank with the preset's all-labels teacher and student. Under
# the preset the 10-fold pair was lopsided either way: student 0.1 - teacher 1.0 -8.4 with both teachers at
# the preset, -3.2 with only the 0.1 teacher at 30 epochs (teacher_steps.yaml, whose 0.1 models this file
# reuses by key). The teacher at 1.0 for 30 epochs is about 5 900 steps (25 min here), its labels and
# student about 15 min more, the 6 000 paired picks about 12 min.
#   ablations sweep experiments/paper_epochs.yaml
name: paper_epochs
description: >
  The teachers at 0.1 and 1.0 of the labels trained the paper's 30 epochs, their labels and students,
  against the preset's all-labels teacher and student, by paired picks on the bank.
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
summary: [teacher, teacher_long, student, student_long, judged]
