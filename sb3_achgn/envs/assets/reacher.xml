<!-- Reacher: two links (mass 0.1, length 1) in a plane without gravity; both joints actuated, scale 0.1. -->
<mujoco model="reacher">
  <include file="common.xml"/>
  <option timestep="0.02" integrator="RK4" gravity="0 0 0">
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
    <motor name="tau1" joint="q1" gear="0.1"/>
    <motor name="tau2" joint="q2" gear="0.1"/>
  </actuator>
</mujoco>
