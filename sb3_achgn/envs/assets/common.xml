<!-- Shared by the seven systems: no friction, damping, contacts or limits (docs/environments.md, "Conventions").
     Included with <include file="common.xml"/> from each system's model. -->
<mujoco>
  <compiler angle="radian" inertiafromgeom="false"/>
  <default>
    <joint damping="0" armature="0" frictionloss="0" limited="false"/>
    <geom contype="0" conaffinity="0" group="1" material="link"/>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
    <default class="cart">
      <geom material="cart"/>
    </default>
    <default class="rail">
      <geom material="rail"/>
    </default>
  </default>
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.85 0.9 0.95" rgb2="0.55 0.6 0.7" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.75 0.78 0.8" rgb2="0.65 0.68 0.7" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
    <material name="link" rgba="0.85 0.45 0.15 1"/>
    <material name="cart" rgba="0.2 0.4 0.75 1"/>
    <material name="rail" rgba="0.4 0.4 0.4 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 -2 6" dir="0 0.3 -1"/>
    <geom name="backdrop" type="plane" size="8 8 0.1" pos="0 2 0" zaxis="0 -1 0" material="grid" group="0"/>
  </worldbody>
</mujoco>
