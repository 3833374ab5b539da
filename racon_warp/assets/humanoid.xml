<!--
  racon_warp humanoid: the 15-body, 28-DoF character of the DeepMimic/AMP family, z up, facing +x.

  Authored for this project from the figures (joint offsets, limits, body shapes and masses) of
  DeepMimic's humanoid3d skeleton (MIT), converted from its y-up frame to z-up by the change of
  basis (x, y, z) -> (x, -z, y). Spherical joints are three hinges (the axis order per joint keeps
  the middle axis away from its large range, so Euler decomposition of mocap rotations stays well
  conditioned); knees and elbows are one hinge about -y, with the data's sign convention. Units:
  metres, kilograms, radians. PD gains: position actuators (kp [N m/rad], kv [N m s/rad]) with
  joint torque limits (actuatorfrcrange [N m]) from the skeleton's TorqueLim. The hands are rigidly fixed to the forearms
  (no joint), as in the data.
-->
<mujoco model="racon_humanoid">
  <compiler angle="radian"/>
  <option timestep="0.008333"/>
  <default>
    <joint type="hinge" limited="true" actuatorfrclimited="true" damping="0" armature="0.01"/>
    <geom condim="3" friction="1.0 0.05 0.05" density="0" rgba="0.47 0.55 0.69 1"/>
    <position ctrllimited="false"/>
  </default>
  <worldbody>
    <body name="pelvis" pos="0 0 0.89">
      <freejoint name="root"/>
      <geom name="pelvis" type="sphere" pos="0 0 0.07" size="0.09" mass="6"/>
      <body name="torso" pos="0 0 0.236151">
        <joint name="abdomen_x" axis="1 0 0" range="-1.2 1.2" actuatorfrcrange="-200 200"/>
        <joint name="abdomen_y" axis="0 1 0" range="-1.2 1.2" actuatorfrcrange="-200 200"/>
        <joint name="abdomen_z" axis="0 0 1" range="-1.2 1.2" actuatorfrcrange="-200 200"/>
        <geom name="torso" type="sphere" pos="0 0 0.12" size="0.11" mass="14"/>
        <body name="head" pos="0 0 0.223894">
          <joint name="neck_x" axis="1 0 0" range="-1 1" actuatorfrcrange="-50 50"/>
          <joint name="neck_y" axis="0 1 0" range="-1 1" actuatorfrcrange="-50 50"/>
          <joint name="neck_z" axis="0 0 1" range="-1 1" actuatorfrcrange="-50 50"/>
          <geom name="head" type="sphere" pos="0 0 0.175" size="0.1025" mass="2"/>
        </body>
        <body name="right_upper_arm" pos="-0.02405 -0.18311 0.2435">
          <joint name="right_shoulder_x" axis="1 0 0" range="-3.14 0.5" actuatorfrcrange="-100 100"/>
          <joint name="right_shoulder_z" axis="0 0 1" range="-1.5 1.5" actuatorfrcrange="-100 100"/>
          <joint name="right_shoulder_y" axis="0 1 0" range="-3.14 0.7" actuatorfrcrange="-100 100"/>
          <geom name="right_upper_arm" type="capsule" fromto="0 0 -0.05 0 0 -0.23" size="0.045" mass="1.5"/>
          <body name="right_lower_arm" pos="0 0 -0.274788">
            <joint name="right_elbow" axis="0 -1 0" range="0 3.14" actuatorfrcrange="-60 60"/>
            <geom name="right_lower_arm" type="capsule" fromto="0 0 -0.0525 0 0 -0.1875" size="0.04" mass="1"/>
            <body name="right_hand" pos="0 0 -0.258947">
              <geom name="right_hand" type="sphere" size="0.04" mass="0.5"/>
            </body>
          </body>
        </body>
        <body name="left_upper_arm" pos="-0.02405 0.18311 0.2435">
          <joint name="left_shoulder_x" axis="1 0 0" range="-0.5 3.14" actuatorfrcrange="-100 100"/>
          <joint name="left_shoulder_z" axis="0 0 1" range="-1.5 1.5" actuatorfrcrange="-100 100"/>
          <joint name="left_shoulder_y" axis="0 1 0" range="-3.14 0.7" actuatorfrcrange="-100 100"/>
          <geom name="left_upper_arm" type="capsule" fromto="0 0 -0.05 0 0 -0.23" size="0.045" mass="1.5"/>
          <body name="left_lower_arm" pos="0 0 -0.274788">
            <joint name="left_elbow" axis="0 -1 0" range="0 3.14" actuatorfrcrange="-60 60"/>
            <geom name="left_lower_arm" type="capsule" fromto="0 0 -0.0525 0 0 -0.1875" size="0.04" mass="1"/>
            <body name="left_hand" pos="0 0 -0.258947">
              <geom name="left_hand" type="sphere" size="0.04" mass="0.5"/>
            </body>
          </body>
        </body>
      </body>
        <body name="right_thigh" pos="0 -0.084887 0">
          <joint name="right_hip_y" axis="0 1 0" range="-2.57 1.57" actuatorfrcrange="-200 200"/>
          <joint name="right_hip_x" axis="1 0 0" range="-1.2 1.2" actuatorfrcrange="-200 200"/>
          <joint name="right_hip_z" axis="0 0 1" range="-1 1" actuatorfrcrange="-200 200"/>
          <geom name="right_thigh" type="capsule" fromto="0 0 -0.06 0 0 -0.36" size="0.055" mass="4.5"/>
          <body name="right_shin" pos="0 0 -0.421546">
            <joint name="right_knee" axis="0 -1 0" range="-3.14 0" actuatorfrcrange="-150 150"/>
            <geom name="right_shin" type="capsule" fromto="0 0 -0.045 0 0 -0.355" size="0.05" mass="3"/>
            <body name="right_foot" pos="0 0 -0.40987">
              <joint name="right_ankle_y" axis="0 1 0" range="-1.57 1.57" actuatorfrcrange="-90 90"/>
              <joint name="right_ankle_x" axis="1 0 0" range="-1 1" actuatorfrcrange="-90 90"/>
              <joint name="right_ankle_z" axis="0 0 1" range="-1 1" actuatorfrcrange="-90 90"/>
              <geom name="right_foot" type="box" pos="0.045 0 -0.0225" size="0.0885 0.045 0.0275" mass="1"/>
            </body>
          </body>
        </body>
        <body name="left_thigh" pos="0 0.084887 0">
          <joint name="left_hip_y" axis="0 1 0" range="-2.57 1.57" actuatorfrcrange="-200 200"/>
          <joint name="left_hip_x" axis="1 0 0" range="-1.2 1.2" actuatorfrcrange="-200 200"/>
          <joint name="left_hip_z" axis="0 0 1" range="-1 1" actuatorfrcrange="-200 200"/>
          <geom name="left_thigh" type="capsule" fromto="0 0 -0.06 0 0 -0.36" size="0.055" mass="4.5"/>
          <body name="left_shin" pos="0 0 -0.421546">
            <joint name="left_knee" axis="0 -1 0" range="-3.14 0" actuatorfrcrange="-150 150"/>
            <geom name="left_shin" type="capsule" fromto="0 0 -0.045 0 0 -0.355" size="0.05" mass="3"/>
            <body name="left_foot" pos="0 0 -0.40987">
              <joint name="left_ankle_y" axis="0 1 0" range="-1.57 1.57" actuatorfrcrange="-90 90"/>
              <joint name="left_ankle_x" axis="1 0 0" range="-1 1" actuatorfrcrange="-90 90"/>
              <joint name="left_ankle_z" axis="0 0 1" range="-1 1" actuatorfrcrange="-90 90"/>
              <geom name="left_foot" type="box" pos="0.045 0 -0.0225" size="0.0885 0.045 0.0275" mass="1"/>
            </body>
          </body>
        </body>
    </body>
  </worldbody>
  <actuator>
    <position name="abdomen_x" joint="abdomen_x" kp="600" kv="60"/>
    <position name="abdomen_y" joint="abdomen_y" kp="600" kv="60"/>
    <position name="abdomen_z" joint="abdomen_z" kp="600" kv="60"/>
    <position name="neck_x" joint="neck_x" kp="200" kv="20"/>
    <position name="neck_y" joint="neck_y" kp="200" kv="20"/>
    <position name="neck_z" joint="neck_z" kp="200" kv="20"/>
    <position name="right_shoulder_x" joint="right_shoulder_x" kp="300" kv="30"/>
    <position name="right_shoulder_z" joint="right_shoulder_z" kp="300" kv="30"/>
    <position name="right_shoulder_y" joint="right_shoulder_y" kp="300" kv="30"/>
    <position name="right_elbow" joint="right_elbow" kp="200" kv="20"/>
    <position name="left_shoulder_x" joint="left_shoulder_x" kp="300" kv="30"/>
    <position name="left_shoulder_z" joint="left_shoulder_z" kp="300" kv="30"/>
    <position name="left_shoulder_y" joint="left_shoulder_y" kp="300" kv="30"/>
    <position name="left_elbow" joint="left_elbow" kp="200" kv="20"/>
    <position name="right_hip_y" joint="right_hip_y" kp="500" kv="50"/>
    <position name="right_hip_x" joint="right_hip_x" kp="500" kv="50"/>
    <position name="right_hip_z" joint="right_hip_z" kp="500" kv="50"/>
    <position name="right_knee" joint="right_knee" kp="500" kv="50"/>
    <position name="right_ankle_y" joint="right_ankle_y" kp="300" kv="30"/>
    <position name="right_ankle_x" joint="right_ankle_x" kp="300" kv="30"/>
    <position name="right_ankle_z" joint="right_ankle_z" kp="300" kv="30"/>
    <position name="left_hip_y" joint="left_hip_y" kp="500" kv="50"/>
    <position name="left_hip_x" joint="left_hip_x" kp="500" kv="50"/>
    <position name="left_hip_z" joint="left_hip_z" kp="500" kv="50"/>
    <position name="left_knee" joint="left_knee" kp="500" kv="50"/>
    <position name="left_ankle_y" joint="left_ankle_y" kp="300" kv="30"/>
    <position name="left_ankle_x" joint="left_ankle_x" kp="300" kv="30"/>
    <position name="left_ankle_z" joint="left_ankle_z" kp="300" kv="30"/>
  </actuator>
</mujoco>
