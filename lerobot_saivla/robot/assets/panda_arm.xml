<!--
  One Franka Emika Panda arm with its parallel-jaw hand, for MjSpec.attach (bimanual scene: "left/", "right/").

  Kinematics: the real Panda (the body offsets and joint frames of mujoco_menagerie/franka_emika_panda, i.e.
  Franka's modified DH parameters d1=0.333, d3=0.316, a4=0.0825, a5=-0.0825, d5=0.384, a7=0.088, flange 0.107,
  hand rotated -45 deg about the flange z axis) and Franka's joint limits. Geometry: low-poly capsules and
  boxes that cover the links (rendering the visual meshes costs ~146 ms per 256^2 frame on a 2-core CPU;
  primitives ~18 ms). Masses are Franka's per link; inertias are those of the covering primitives.

  Site `tcp`: the grasp centre between the finger pads, 0.0864 m from the hand origin (Franka's fingertip TCP is
  at 0.1034 m). Units: metres, radians, kilograms, seconds. The hand is one open/close DoF: `finger_joint1` (0 = closed,
  0.04 = open, metres of travel per finger) drives `finger_joint2` through an equality constraint.
  Actuators: position servos on the 7 joints (ctrlrange = joint range) and on the finger (0..0.04 m).
  Bodies are gravity-compensated (`gravcomp`), so the servos track their targets closely.
-->
<mujoco model="panda_arm">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="panda">
      <joint axis="0 0 1" range="-2.8973 2.8973" armature="0.1" damping="1"/>
      <position ctrlrange="-2.8973 2.8973" kp="600" dampratio="1" forcerange="-87 87"/>
      <geom type="capsule" size="0.055" rgba="0.92 0.92 0.95 1" contype="1" conaffinity="1" group="2"
            friction="1 0.05 0.001" density="0"/>
      <default class="panda_wrist">
        <position forcerange="-12 12" kp="300"/>
      </default>
      <default class="panda_accent">
        <geom rgba="0.15 0.15 0.17 1"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="5"/>
        <geom type="box" size="0.011 0.009 0.022" pos="0 0.009 0.028" rgba="0.15 0.15 0.17 1"
              friction="1.5 0.05 0.001" condim="4" priority="1" solref="0.01 1" solimp="0.95 0.99 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="panda" gravcomp="1">
      <inertial mass="0.629769" pos="-0.041 0 0.05" diaginertia="0.0032 0.0035 0.0030"/>
      <geom name="base" type="cylinder" size="0.07 0.07" pos="0 0 0.07" class="panda_accent"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.970684" pos="0.0039 0.0021 -0.0476" diaginertia="0.70337 0.70661 0.0091170"/>
        <joint name="joint1"/>
        <geom fromto="0 0 -0.19 0 0 -0.02" size="0.06"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial mass="0.646926" pos="-0.0031 -0.0287 0.0035" diaginertia="0.0079620 0.028110 0.025995"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom fromto="0 0 0 0 -0.25 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial mass="3.228604" pos="0.0275 0.0393 -0.0665" diaginertia="0.037242 0.036155 0.010830"/>
            <joint name="joint3"/>
            <geom fromto="0 0 -0.12 0.0825 0 -0.02" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial mass="3.587895" pos="-0.0532 0.1044 0.0275" diaginertia="0.025853 0.019552 0.028323"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom fromto="0 0 0 -0.0825 0.12 0" size="0.055" class="panda_accent"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial mass="1.225946" pos="-0.0120 0.0411 -0.0384" diaginertia="0.035549 0.029474 0.008627"/>
                <joint name="joint5"/>
                <geom fromto="0 0 -0.27 0 0 -0.05" size="0.05"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial mass="1.666555" pos="0.0601 -0.0141 -0.0105" diaginertia="0.0019640 0.0043540 0.0054330"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom fromto="0 0 -0.02 0.088 0 0" size="0.045" class="panda_accent"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial mass="0.735522" pos="0.0105 -0.0043 0.0616" diaginertia="0.012516 0.010027 0.0048500"/>
                    <joint name="joint7"/>
                    <geom type="cylinder" size="0.04 0.03" pos="0 0 0.06"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="palm" type="box" size="0.022 0.095 0.028" pos="0 0 0.028" class="panda_accent"/>
                      <site name="tcp" pos="0 0 0.0864" size="0.006" rgba="1 0.2 0.2 0" group="4"/>
                      <camera name="wrist" pos="0.065 0 0.03" xyaxes="0 -1 0 -0.95 0 -0.3" fovy="75"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial mass="0.015" pos="0 0.01 0.02" diaginertia="2.4e-6 2.4e-6 1.0e-6"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom name="left_pad" class="finger"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial mass="0.015" pos="0 0.01 0.02" diaginertia="2.4e-6 2.4e-6 1.0e-6"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom name="right_pad" class="finger"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- The covering capsules of links two apart overlap at the joints; the real links do not collide there. -->
  <contact>
    <exclude body1="link0" body2="link2"/>
    <exclude body1="link1" body2="link3"/>
    <exclude body1="link2" body2="link4"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link5" body2="link7"/>
    <exclude body1="link6" body2="hand"/>
    <exclude body1="hand" body2="left_finger"/>
    <exclude body1="hand" body2="right_finger"/>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solref="0.005 1"/>
  </equality>

  <actuator>
    <position name="joint1" joint="joint1" class="panda"/>
    <position name="joint2" joint="joint2" class="panda" ctrlrange="-1.7628 1.7628"/>
    <position name="joint3" joint="joint3" class="panda"/>
    <position name="joint4" joint="joint4" class="panda" ctrlrange="-3.0718 -0.0698"/>
    <position name="joint5" joint="joint5" class="panda_wrist"/>
    <position name="joint6" joint="joint6" class="panda_wrist" ctrlrange="-0.0175 3.7525"/>
    <position name="joint7" joint="joint7" class="panda_wrist"/>
    <position name="gripper" joint="finger_joint1" kp="300" dampratio="1" ctrlrange="0 0.04" forcerange="-5 5"/>
  </actuator>
</mujoco>
