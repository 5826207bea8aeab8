# Pick, out of view and back: sim_pick's grasp and lift, then a carry 30 cm sideways (across the
# approach, towards the robot's base; at seeds 0, 2 and 4 the planner cuts it to 24-25 cm, where the
# camera keeps clear of the upper arm) and back to the lifted pose (return_s), turned a quarter turn
# about the vertical on the way (return_turn_deg), watched by a narrow portrait camera (240x320, 30 Hz,
# 14 x 18 degrees) 80 cm from the object on the fingers' side. The carry takes the object out of the
# image for over a second; the DepthTracker says lost once less than half of the object is in the
# image, the estimator holds the pose by touch (held_by_touch) and the tracker takes the object back
# from the estimator's pose when it comes into view again. The turn is why the tracker alone does not
# come back: brought back as it left, the object came into view again where the lost tracker had frozen,
# and the tracker alone took it back by itself.
# Run: vitadrake simulate --scenario diagrams/sim_pick_out_of_view.yaml
random_seed: 0
duration_s: 9.5
robots:
  - name: right
    arm: models/arms/ur5e.yaml
    hand: models/hands/ability_hand_right.yaml
    X_WB: {translation: [0.0, 0.0, 0.0]}
objects:
  - name: camera
    description: models/objects/camera/camera.yaml
    # Each random_seed draws where the object stands: +-3 cm around (0.5, 0.2) on the table, turned by
    # up to +-20 degrees about the vertical.
    X_WO_initial:
      translation: !UniformVector {min: [0.47, 0.17, 0.0379], max: [0.53, 0.23, 0.0379]}
      rotation: !Rpy {deg: !UniformVector {min: [0, 0, -20], max: [0, 0, 20]}}
task:
  name: pick
  parameters: {carry_m: 0.30, carry_s: 1.5, return_s: 1.5, return_turn_deg: 90}
cameras:
  - name: camera0
    width: 240
    height: 320
    fps: 30.0
    focal: {y: 1000.0}
    depth: true
    label: true
    clipping_near: 0.05
    clipping_far: 3.0
    z_near: 0.1
    z_far: 3.0
    X_PB:
      # 80 cm from the object along the approach (the hand's fingers point at it), 14 cm above the
      # table, looking back at it level: it sees 19 cm across and 26 cm up, the table-top pose and the
      # lifted one; the carry leaves that window for about 1.5 s.
      translation: [0.5, 1.0, 0.14]
      rotation: !Rpy {deg: [-90.0, 0.0, 180.0]}
backbone:
  name: depth_tracker
estimator:
  # theta_c: the paper's 5 cm lets a pose 5 cm off pass the contact check; at 1 cm a pose whose taxels
  # float off its surface is refined.
  feasibility: {contact_threshold_m: 0.01}
