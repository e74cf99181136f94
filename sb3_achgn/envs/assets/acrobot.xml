<!-- Acrobot: two links (mass 0.1, length 1), only the elbow q2 actuated, scale 1.75. -->
<mujoco model="acrobot">
  <include file="common.xml"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.8">
    <!-- No contacts, limits or equalities: the constraint solver would have nothing to do. -->
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <geom name="base" type="sphere" size="0.06" class="rail"/>
    <body name="link1" pos="0 0 0">
      <joint name="q1" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.008333333333333333 0.008333333333333333 0.0001"/>
      <geom name="rod1" type="capsule" fromto="0 0 0 0 0 1" size="0.04"/>
      <body name="link2" pos="0 0 1">
        <joint name="q2" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.008333333333333333 0.008333333333333333 0.0001"/>
        <geom name="rod2" type="capsule" fromto="0 0 0 0 0 1" size="0.04"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau2" joint="q2" gear="1.75"/>
  </actuator>
</mujoco>
