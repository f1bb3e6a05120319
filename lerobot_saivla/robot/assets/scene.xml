<!--
  The bimanual tabletop scene without robots: table, pot, lights, the main camera. `lerobot_saivla.robot.model`
  attaches two `panda_arm.xml` arms ("left/", "right/") and adds the task objects with MjSpec.

  World frame: origin at the centre of the table top, x towards the main camera (the robots' front), y to the
  robots' left, z up. Units: metres, kilograms, seconds. Physics timestep 2 ms; the env's control rate is 20 Hz
  (25 physics steps per control step).
-->
<mujoco model="saivla_bimanual_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <visual>
    <global offwidth="1028" offheight="1028"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0.05 0.05 0.05"/>
  </visual>

  <default>
    <default class="scene">
      <geom contype="1" conaffinity="1" friction="1 0.05 0.001"/>
      <default class="pot_wall">
        <geom type="box" size="0.012 0.042 0.04" rgba="0.25 0.25 0.28 1" condim="3"/>
      </default>
    </default>
  </default>

  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.32 0.34 0.37" rgb2="0.28 0.30 0.33" width="64" height="64"/>
    <material name="floor" texture="floor" texrepeat="6 6"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.6 0.4 1.8" dir="-0.3 -0.2 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.75" material="floor" class="scene"/>
    <body name="table" childclass="scene">
      <geom name="table_top" type="box" size="0.6 0.6 0.025" pos="0 0 -0.025" rgba="0.58 0.43 0.28 1"/>
      <geom name="table_leg" type="box" size="0.5 0.5 0.35" pos="0 0 -0.4" rgba="0.45 0.33 0.22 1" contype="0" conaffinity="0"/>
    </body>
    <!-- Pot: an open octagonal container, inner radius ~0.085 m, rim at z = 0.08 m. Moved by the task at reset. -->
    <body name="pot" mocap="true" pos="0.1 0 0" childclass="scene">
      <geom name="pot_bottom" type="cylinder" size="0.1 0.005" pos="0 0 0.005" rgba="0.22 0.22 0.25 1"/>
      <geom class="pot_wall" pos="0.095 0 0.045"/>
      <geom class="pot_wall" pos="0.0672 0.0672 0.045" euler="0 0 0.7854"/>
      <geom class="pot_wall" pos="0 0.095 0.045" euler="0 0 1.5708"/>
      <geom class="pot_wall" pos="-0.0672 0.0672 0.045" euler="0 0 2.3562"/>
      <geom class="pot_wall" pos="-0.095 0 0.045"/>
      <geom class="pot_wall" pos="-0.0672 -0.0672 0.045" euler="0 0 0.7854"/>
      <geom class="pot_wall" pos="0 -0.095 0.045" euler="0 0 1.5708"/>
      <geom class="pot_wall" pos="0.0672 -0.0672 0.045" euler="0 0 2.3562"/>
      <site name="pot_center" pos="0 0 0.01" size="0.005" group="4"/>
    </body>
    <!-- Main view: in front of the robots, looking back and down at the table (paper: captured at 1028x800). -->
    <camera name="main" pos="1.25 0 1.15" xyaxes="0 1 0 -0.555 0 0.832" fovy="52"/>
  </worldbody>
</mujoco>
