<!-- mjdrift 1/10-scale 4WD drift car with a locked differential.
     See models/README.md for the parameters and how they were chosen.
     Actuator lag/delay/limits and tyre friction below are the nominal values of
     mjdrift/config/params.toml; mjdrift.sim re-applies that file on every load. -->
<mujoco model="rc_car">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="1"/>

  <default>
    <default class="rc_car">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" density="0"/>
      </default>
      <default class="body_collision">
        <geom group="2" contype="1" conaffinity="0" condim="3"/>
      </default>
      <default class="tyre">
        <!-- Sphere tyres: one clean point contact per wheel, no edge chatter. priority makes
             the tyre's friction the contact's friction whatever the floor says. solref 0.03 s:
             a sliding soft contact is pushed off the floor, less the softer its reference
             (0.01 s: a tyre under 20 % of its load 86 % of the physics steps, 0.03 s: 65 %). -->
        <geom type="sphere" size="0.05" group="3" contype="1" conaffinity="0" condim="3"
              priority="1" friction="0.37 0.005 0.0001" solref="0.03 1" solimp="0.9 0.95 0.001"
              mass="0.08"/>
      </default>
      <default class="suspension">
        <!-- Per-corner spring-damper: about 5 Hz sprung-mass heave, 0.7 of critical damping. -->
        <joint type="slide" axis="0 0 1" range="-0.02 0.02" stiffness="600" springref="-0.0125"
               damping="25" armature="0.01"/>
      </default>
      <default class="steer">
        <joint type="hinge" axis="0 0 1" range="-0.5 0.5" damping="0.02" armature="0.0005"/>
      </default>
      <default class="wheel">
        <!-- armature: motor rotor and gearbox inertia reflected to each wheel. -->
        <joint type="hinge" axis="0 1 0" damping="0.0005" armature="0.0004"/>
      </default>
      <default class="drivetrain">
        <!-- Stiff joint couplings: shafts and gears of a locked differential barely twist. -->
        <equality solref="0.002 1" solimp="0.99 0.999 0.001"/>
      </default>
      <default class="tyre_visual">
        <geom type="cylinder" size="0.05 0.02" zaxis="0 1 0" group="2" contype="0"
              conaffinity="0" density="0" rgba="0.1 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="body_paint" rgba="0.85 0.15 0.1 1" specular="0.5"/>
    <material name="chassis_plate" rgba="0.2 0.2 0.22 1"/>
    <material name="rim" rgba="0.8 0.8 0.8 1"/>
  </asset>

  <worldbody>
    <!-- Chassis origin: on the ground plane under the axle midpoint... the free joint sits at
         wheel-axle height; wheel centres are at z = 0 in the chassis frame. -->
    <body name="chassis" pos="0 0 0.05" childclass="rc_car">
      <freejoint name="root"/>
      <!-- Sprung mass 2.4 kg: plate, battery, motor/ESC and shell. The battery sits slightly
           behind the axle midpoint, so the CoM is 0.165 m behind the front axle. -->
      <geom name="plate" class="body_collision" type="box" size="0.19 0.085 0.006" pos="0 0 0.006"
            mass="0.8" material="chassis_plate"/>
      <geom name="battery" class="visual" type="box" size="0.07 0.035 0.018" pos="-0.04 0 0.03"
            mass="0.9" rgba="0.15 0.3 0.6 1"/>
      <geom name="motor" class="visual" type="cylinder" size="0.018 0.03" pos="0.04 0 0.03"
            zaxis="1 0 0" mass="0.4" rgba="0.5 0.5 0.5 1"/>
      <geom name="shell" class="body_collision" type="box" size="0.17 0.08 0.025" pos="0 0 0.06"
            mass="0.3" material="body_paint"/>
      <site name="imu" pos="0 0 0.02"/>

      <body name="front_left" pos="0.15 0.12 0">
        <joint name="susp_front_left" class="suspension"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <body name="knuckle_front_left">
          <joint name="steer_left" class="steer"/>
          <inertial pos="0 0 0" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
          <body name="wheel_front_left">
            <joint name="wheel_front_left" class="wheel"/>
            <geom name="tyre_front_left" class="tyre"/>
            <geom class="tyre_visual"/>
            <geom class="visual" type="cylinder" size="0.03 0.021" zaxis="0 1 0" material="rim"/>
          </body>
        </body>
      </body>
      <body name="front_right" pos="0.15 -0.12 0">
        <joint name="susp_front_right" class="suspension"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <body name="knuckle_front_right">
          <joint name="steer_right" class="steer"/>
          <inertial pos="0 0 0" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
          <body name="wheel_front_right">
            <joint name="wheel_front_right" class="wheel"/>
            <geom name="tyre_front_right" class="tyre"/>
            <geom class="tyre_visual"/>
            <geom class="visual" type="cylinder" size="0.03 0.021" zaxis="0 1 0" material="rim"/>
          </body>
        </body>
      </body>
      <body name="rear_left" pos="-0.15 0.12 0">
        <joint name="susp_rear_left" class="suspension"/>
        <inertial pos="0 0 0" mass="0.08" diaginertia="2e-5 2e-5 2e-5"/>
        <body name="wheel_rear_left">
          <joint name="wheel_rear_left" class="wheel"/>
          <geom name="tyre_rear_left" class="tyre"/>
          <geom class="tyre_visual"/>
          <geom class="visual" type="cylinder" size="0.03 0.021" zaxis="0 1 0" material="rim"/>
        </body>
      </body>
      <body name="rear_right" pos="-0.15 -0.12 0">
        <joint name="susp_rear_right" class="suspension"/>
        <inertial pos="0 0 0" mass="0.08" diaginertia="2e-5 2e-5 2e-5"/>
        <body name="wheel_rear_right">
          <joint name="wheel_rear_right" class="wheel"/>
          <geom name="tyre_rear_right" class="tyre"/>
          <geom class="tyre_visual"/>
          <geom class="visual" type="cylinder" size="0.03 0.021" zaxis="0 1 0" material="rim"/>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <!-- Locked differential: every wheel hinge follows the front-left one. -->
    <joint name="lock_front" class="drivetrain" joint1="wheel_front_right" joint2="wheel_front_left" polycoef="0 1 0 0 0"/>
    <joint name="lock_rear_left" class="drivetrain" joint1="wheel_rear_left" joint2="wheel_front_left" polycoef="0 1 0 0 0"/>
    <joint name="lock_rear_right" class="drivetrain" joint1="wheel_rear_right" joint2="wheel_front_left" polycoef="0 1 0 0 0"/>
    <!-- Parallel steering linkage: both knuckles turn together. -->
    <joint name="steering_link" class="drivetrain" joint1="steer_right" joint2="steer_left" polycoef="0 1 0 0 0"/>
  </equality>

  <contact>
    <exclude body1="chassis" body2="wheel_front_left"/>
    <exclude body1="chassis" body2="wheel_front_right"/>
    <exclude body1="chassis" body2="wheel_rear_left"/>
    <exclude body1="chassis" body2="wheel_rear_right"/>
  </contact>

  <actuator>
    <!-- steering: command = front wheel angle delta (rad), servo with lag and delay. -->
    <general name="steering" joint="steer_left" ctrlrange="-0.45 0.45" dyntype="filterexact"
             dynprm="0.03" gaintype="fixed" gainprm="20" biastype="affine" biasprm="0 -20 -0.4"
             forcerange="-3 3" nsample="12" delay="0.01" interp="zoh"/>
    <!-- drive: command = wheel speed omega (rad/s), locked drivetrain, lag and delay. -->
    <general name="drive" joint="wheel_front_left" ctrlrange="0 200" dyntype="filterexact"
             dynprm="0.05" gaintype="fixed" gainprm="0.5" biastype="affine" biasprm="0 0 -0.5"
             forcerange="-2 2" nsample="12" delay="0.01" interp="zoh"/>
  </actuator>

  <sensor>
    <framepos name="chassis_pos" objtype="body" objname="chassis"/>
    <framequat name="chassis_quat" objtype="body" objname="chassis"/>
    <jointvel name="wheel_speed" joint="wheel_front_left"/>
  </sensor>
</mujoco>
