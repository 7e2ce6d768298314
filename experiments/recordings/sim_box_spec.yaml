# The spec that reads a box_grasp recording written by ivadjax.io.write_mcap
# (the same as io.written_spec(FILE) for it): features, annotations, episode markers.
signals:
  - topic: /ivadjax/features
    fields: [ee_x, ee_y, ee_z, ee_pitch, force_x, force_y, force_z, dist_contact, slide]
    names: [ee_x, ee_y, ee_z, ee_pitch, force_x, force_y, force_z, dist_contact, slide]
rate: 50.0
clock: header
max_gap: 0.05
marker_topic: /ivadjax/episode
annotation_topic: /ivadjax/annotation
skill_names: [approach, push_down, lock, rotate]
anomaly_names: [none, missed_box, locked_slide, push_free, pull_contact]
