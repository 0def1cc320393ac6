# Another replicate of the label fractions where one seed of label_fraction.yaml left teacher and student
# inside each other's intervals (0.02, 0.1) or level (1.0): each replicate draws another labelled subset
# and another initialisation for the teacher, and its student follows; the dataset and the proxy are the
# label-fraction study's, reused (a new `seed` would recollect them). Replicate 0 is label_fraction.yaml.
#   ablations sweep experiments/label_fraction_replicates.yaml
#   ablations runs label_fraction_replicates
name: label_fraction_replicates
description: >
  Replicate 1 of the teacher/student pair at label fractions 0.02, 0.1 and 1.0, on the dataset
  and proxy of the label-fraction study; judged by the proxy on the human-labelled validation scenes.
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
    grid: {label_fraction: [0.02, 0.1, 1.0], replicate: [1]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
summary: [teacher, student]
