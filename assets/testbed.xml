<!--
  pfr-mujoco testbed: ego car (chassis on a free joint, four sliding suspension corners with
  springs and dampers, two steered front wheels on position servos, four spinning wheels with
  drive/brake motors), a straight road, and a mocap obstacle vehicle.

  This is a template: every dollar-placeholder is filled in by pfr_mujoco/plant/model.py from
  VehicleParams (the one source of vehicle and tyre parameters) and the scenario. The values are
  mirrored into <custom> so that a compiled model describes itself.

  Wheels are spheres with condim="1" and zero friction: MuJoCo supplies only the normal load; the
  tyre forces come from a tyre law applied at the contact point each step (see plant/tyres.py).
  Collision bits: ground 1; wheels 2 (collide with ground); chassis 4 (ground and obstacle);
  obstacle 8 (chassis and wheels).
-->
<mujoco model="pfr_testbed">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="$timestep" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>
  <size memory="4M"/>

  <custom>
$custom
  </custom>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture name="asphalt" type="2d" builtin="checker" rgb1="0.22 0.22 0.24" rgb2="0.25 0.25 0.27"
             width="512" height="512"/>
    <material name="road" texture="asphalt" texrepeat="200 4"/>
    <material name="paint" rgba="0.95 0.95 0.95 1"/>
    <material name="ego" rgba="0.15 0.45 0.85 1"/>
    <material name="obstacle" rgba="0.85 0.25 0.15 1"/>
    <material name="tyre" rgba="0.05 0.05 0.05 1"/>
  </asset>

  <worldbody>
    <light pos="0 0 50" dir="0 0 -1" directional="true"/>
    <geom name="ground" type="plane" size="$road_half_length $road_half_width 0.1"
          pos="$road_center_x $road_center_y 0" material="road" condim="1" friction="0 0 0"
          contype="1" conaffinity="2"/>
$markings

    <body name="chassis" pos="$x0 $y0 0" euler="0 0 $yaw0">
      <freejoint name="chassis"/>
      <inertial pos="$chassis_com_x 0 $chassis_com_z" mass="$chassis_mass"
                diaginertia="$chassis_ixx $chassis_iyy $chassis_izz"/>
      <geom name="body" type="box" pos="$body_center_x 0 $body_center_z"
            size="$body_half_length $body_half_width $body_half_height" material="ego"
            contype="4" conaffinity="9" condim="3" friction="0.5 0.005 0.0001"/>
      <site name="cg" pos="0 0 $cg_height" size="0.05"/>
$corners
    </body>

    <body name="obstacle" mocap="true" pos="$obs_x0 $obs_y0 0" euler="0 0 $obs_yaw0">
      <geom name="obstacle_body" type="box" pos="0 0 $obs_center_z"
            size="$obs_half_length $obs_half_width $obs_half_height" material="obstacle"
            contype="8" conaffinity="6" condim="3" friction="0.5 0.005 0.0001"/>
    </body>
  </worldbody>

  <actuator>
    <position name="steer_fl" joint="steer_fl" kp="$steer_kp" kv="$steer_kv" ctrlrange="-$max_steer $max_steer"/>
    <position name="steer_fr" joint="steer_fr" kp="$steer_kp" kv="$steer_kv" ctrlrange="-$max_steer $max_steer"/>
    <motor name="torque_fl" joint="spin_fl" ctrlrange="-$max_wheel_torque $max_wheel_torque"/>
    <motor name="torque_fr" joint="spin_fr" ctrlrange="-$max_wheel_torque $max_wheel_torque"/>
    <motor name="torque_rl" joint="spin_rl" ctrlrange="-$max_wheel_torque $max_wheel_torque"/>
    <motor name="torque_rr" joint="spin_rr" ctrlrange="-$max_wheel_torque $max_wheel_torque"/>
  </actuator>

  <sensor>
$sensors
  </sensor>
</mujoco>
