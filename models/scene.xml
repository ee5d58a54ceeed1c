<!-- mjdrift scene: flat floor, lights, a camera following the car and a top-down camera. -->
<mujoco model="rc_car scene">
  <include file="rc_car.xml"/>

  <statistic center="0 0 0.1" extent="3"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-25" offwidth="1280" offheight="720"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.4 0.6 0.8" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.32 0.33 0.35"
             rgb2="0.28 0.29 0.31" markrgb="0.7 0.7 0.7" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="1 1"
              reflectance="0.05"/>
  </asset>

  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="1"
          conaffinity="1" condim="3"/>
    <camera name="track" mode="targetbody" target="chassis" pos="-2.5 -2.5 2.2"/>
    <camera name="top" pos="0 0 9" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
</mujoco>
