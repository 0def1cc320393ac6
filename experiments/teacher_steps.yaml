# The likeliest cause left for the 10-fold claim at 0.1/1.0 (not reproduced under the preset of c6e69ae:
# student 0.1 - teacher 1.0 -8.4 [-11.6, -5.2]): the low-fraction teacher's training. At 0.1 of the labels
# a teacher trains the 300-step floor under either preset (its 4 or 8 epochs are fewer steps), while the
# all-labels teacher's 1 584 steps gave it 10.6 points over its 792. Here the teacher at 0.1 trains the
# paper's 30 epochs (about 600 steps, twice the floor), labels the same scenes, and its student learns
# from them, beside the preset's teacher and student at 0.1 and the teacher at 1.0 of
# label_fraction_decisive.yaml (same keys), all on the shared bank.
#   ablations sweep experiments/teacher_steps.yaml
name: teacher_steps
description: >
  The teacher at 0.1 of the labels trained the paper's 30 epochs instead of the 300-step floor, its
  labels and student, against the preset's pair and the all-labels teacher, by paired picks on the bank.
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
    grid: {label_fraction: [0.1, 1.0]}
  teacher_long:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [0.1], epochs: [30]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
    exclude: [{label_fraction: 1.0}]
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
        - [teacher_long:label_fraction:0.1:epochs:30, teacher:label_fraction:0.1]
        - [student_long:label_fraction:0.1:epochs:30, student:label_fraction:0.1]
        - [student_long:label_fraction:0.1:epochs:30, teacher_long:label_fraction:0.1:epochs:30]
        - [student_long:label_fraction:0.1:epochs:30, teacher:label_fraction:1]
        - [student:label_fraction:0.1, teacher:label_fraction:1]
    resources: {cpus: 1, actors: auto}
summary: [teacher, teacher_long, student, student_long, judged]
