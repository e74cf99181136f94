<!-- Cart2pole: a cart (mass 1) with two links (mass 0.1, length 1); the cart is pushed, scale 10. -->
<mujoco model="cart2pole">
  <include file="common.xml"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 -9.8">
    <!-- No contacts, limits or equalities: the constraint solver would have nothing to do. -->
    <flag contact="disable" constraint="disable" actuation="enable" passive="disable" sensor="disable" warmstart="disable" filterparent="disable" midphase="disable" island="disable"/>
  </option>
  <worldbody>
    <geom name="rail" type="capsule" fromto="-4 0.15 0 4 0.15 0" size="0.02" class="rail"/>
    <body name="cart" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.25 0.1 0.12" class="cart"/>
      <body name="link1" pos="0 0 0">
        <joint name="theta1" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.008333333333333333 0.008333333333333333 0.0001"/>
        <geom name="rod1" type="capsule" fromto="0 0 0 0 0 1" size="0.04"/>
        <body name="link2" pos="0 0 1">
          <joint name="theta2" type="hinge" axis="0 1 0"/>
          <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.008333333333333333 0.008333333333333333 0.0001"/>
          <geom name="rod2" type="capsule" fromto="0 0 0 0 0 1" size="0.04"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="x" gear="10.0"/>
  </actuator>
</mujoco>
