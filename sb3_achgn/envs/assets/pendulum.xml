<!-- Pendulum: a point mass m = 1 at distance 1 from the pivot; q = 0 is upright (docs/environments.md). -->
<mujoco model="pendulum">
  <include file="common.xml"/>
  <option timestep="0.02" integrator="RK4" gravity="0 0 -9.8">
    <!-- No contacts, limits or equalities: the constraint solver would have nothing to do. -->
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="q1" type="hinge" axis="0 1 0"/>
      <!-- A point mass: MuJoCo needs a positive inertia, 1e-12 changes M by 1e-12. -->
      <inertial pos="0 0 1" mass="1" diaginertia="1e-12 1e-12 1e-12"/>
      <geom name="rod1" type="capsule" fromto="0 0 0 0 0 1" size="0.02"/>
      <geom name="bob" type="sphere" pos="0 0 1" size="0.1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau1" joint="q1" gear="2.0"/>
  </actuator>
</mujoco>
