<!--
  clothwm gantry gripper: a Cartesian gantry (x, y, z slides) carrying a parallel jaw over the table plane z = 0.

  Frames. The z slide's body "tool" has its origin at the bottom centre of the jaw (the tip), so with every joint
  at zero the tip is at the world origin and the joint values x, y, z are the tip's world coordinates. Each finger
  slides outward along world -x (left) or +x (right) from the jaw's centre line; its joint value is the distance of
  its inner face from that line, so the jaw gap is q_left + q_right.

  Physics. Only what the primitive needs: no contacts and no constraint solver (the cloth is coupled one way, in
  Warp), no joint limits (simcloth/gripper.py clamps the targets instead; limits would add constraint rows to every
  MJX step), and gravcomp="1" on every moving body (a counterbalanced z axis, so z never sags under its servo).
  Body masses are set with explicit inertials; the geoms are for drawing only.

  Servos. Each joint has a position servo tuned for the reflected mass m it moves (x: 3.6 kg, y: 1.6 kg,
  z: 0.6 kg, each finger: 0.05 kg plus 0.45 kg armature, the reflected rotor inertia of a leadscrew finger drive)
  to the same natural frequency w = 150 rad/s (~24 Hz) and damping ratio zeta = 1.25:  kp = m w^2,  kv = 2 zeta m w.
  The finger armature also keeps x accelerations from swinging the fingers about the tool: with 0.05 kg fingers
  alone the jaw centre overshot the planned carry speed by 1.7 %, with the armature by < 0.1 %.  Overdamped so that the tool never overshoots its target or the
  planned speed (at 5 ms steps with implicitfast, zeta = 1 would overshoot the planned speed by ~1 %); while the
  target ramps at speed v the tool trails it by about 2 zeta v / w (3.5 mm at 0.3 m/s, measured) and it settles
  to 0.1 mm within two 20 ms control steps after a stop. Stable for w * timestep <= 1 (checked by the code).
-->
<mujoco model="clothwm_gantry_gripper">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.005" integrator="implicitfast">
    <flag contact="disable" constraint="disable"/>
  </option>

  <custom>
    <!-- widest jaw gap (m): each finger travels 0.025 m from the centre line -->
    <numeric name="max_opening" data="0.05"/>
  </custom>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint type="slide" limited="false" damping="0" armature="0"/>
  </default>

  <worldbody>
    <geom name="table" type="plane" size="0.8 0.8 0.01" rgba="0.55 0.5 0.45 1"/>
    <light pos="0 0 2.5" dir="0 0 -1" directional="true"/>

    <!-- bridge spanning y, riding on rails along x, 0.8 m above the table -->
    <body name="bridge" gravcomp="1">
      <joint name="x" axis="1 0 0"/>
      <inertial pos="0 0 0.8" mass="2.0" diaginertia="0.1 0.01 0.1"/>
      <geom name="bridge" type="box" pos="0 0 0.8" size="0.02 0.75 0.02" rgba="0.3 0.3 0.35 1"/>

      <!-- saddle moving along the bridge -->
      <body name="saddle" gravcomp="1">
        <joint name="y" axis="0 1 0"/>
        <inertial pos="0 0 0.8" mass="1.0" diaginertia="0.002 0.002 0.002"/>
        <geom name="saddle" type="box" pos="0 0 0.8" size="0.04 0.04 0.03" rgba="0.35 0.35 0.4 1"/>

        <!-- vertical tool column; origin = tip (bottom centre of the jaw) -->
        <body name="tool" gravcomp="1">
          <joint name="z" axis="0 0 1"/>
          <inertial pos="0 0 0.2" mass="0.5" diaginertia="0.005 0.005 0.0005"/>
          <geom name="column" type="box" pos="0 0 0.26" size="0.01 0.01 0.2" rgba="0.6 0.6 0.65 1"/>
          <geom name="palm" type="box" pos="0 0 0.05" size="0.035 0.015 0.01" rgba="0.25 0.25 0.3 1"/>

          <!-- fingers: 1 cm thick (x), 2 cm wide (y), 4 cm tall (z) -->
          <body name="finger_left" pos="-0.005 0 0.02" gravcomp="1">
            <joint name="finger_left" axis="-1 0 0" armature="0.45"/>
            <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
            <geom name="finger_left" type="box" size="0.005 0.01 0.02" rgba="0.8 0.25 0.2 1"/>
          </body>
          <body name="finger_right" pos="0.005 0 0.02" gravcomp="1">
            <joint name="finger_right" axis="1 0 0" armature="0.45"/>
            <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
            <geom name="finger_right" type="box" size="0.005 0.01 0.02" rgba="0.8 0.25 0.2 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- order matters: simcloth/gripper.py writes targets as (x, y, z, left half-gap, right half-gap) -->
  <actuator>
    <position name="x" joint="x" kp="81000" kv="1350"/>
    <position name="y" joint="y" kp="36000" kv="600"/>
    <position name="z" joint="z" kp="13500" kv="225"/>
    <position name="finger_left" joint="finger_left" kp="11250" kv="187.5"/>
    <position name="finger_right" joint="finger_right" kp="11250" kv="187.5"/>
  </actuator>
</mujoco>
