# Student success by the number of teacher labels taken per scene, top-n with a proximity ban (the
# paper's table "student-topn", n = 1 ... 4), plus the paper's open question: the same labels
# resampled by the teacher's score of each (weighting: teacher_score) instead of uniformly.
# Two ways to train on n labels per scene: every label every epoch (student, student_weighted: n times
# the steps of top-1) or one of the scene's labels per step (*_per_scene: the same steps for every n,
# as the authors' released code trains), so that the labels' quality and the training length are told apart.
#   ablations sweep experiments/top_n.yaml
name: top_n
description: >
  One teacher (all human labels); pseudo-labels top-n for n = 1 ... 4 (16 of 64 angles); students
  trained on them with uniform sampling (the paper) and with sampling weighted by teacher score, on
  every label each epoch or on one label per scene per step.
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
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16}
    grid: {top_n: [1, 2, 3, 4]}
  # The paper's students (uniform sampling): the same trials as the other studies' students, so the
  # top-1 student is label_fraction's at 1.0, reused rather than retrained.
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  student_weighted:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {weighting: teacher_score}
  student_per_scene:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {label_draw: one_per_scene}
  student_weighted_per_scene:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {weighting: teacher_score, label_draw: one_per_scene}
summary: [pseudo_labels, student, student_weighted, student_per_scene, student_weighted_per_scene]
