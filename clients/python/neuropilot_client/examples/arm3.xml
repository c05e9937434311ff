<!-- A planar arm of three hinge joints for neuropilot's physics-plant example (MuJoCo).
     Links 0.40, 0.32 and 0.24 m (capsules of radius 0.02 m), hinges about z, no gravity (the
     arm moves in the horizontal plane). Joint limits +-2.75, +-2.55, +-2.55 rad: a little beyond
     the joint box the service plans in (+-2.7, +-2.5, +-2.5), so the limits never engage
     inside it.

     Actuation: three velocity servos, each on a fixed tendon that mixes the three joints
     (coefficients C, rows below), force = kv (u - C qdot). With no other forces the steady
     joint velocities are qdot = C^-1 u: C^-1 is the matrix from commands to steady joint
     velocities, with gains 2.5, 3.0 and 2.2 on its diagonal and off-diagonal entries of at least
     0.3 times the diagonal entry of their row. None of this reaches the service: its plant model
     is the identity. tests/test_mujoco.py measures the matrix on the physics.

     Obstacles: two cylinders (posts) in the plane that collide with every link; the links do not
     collide with each other. -->
<mujoco model="neuropilot-arm3">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 0"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.002" armature="0.001" limited="true"/>
    <geom type="capsule" size="0.02" density="800" contype="1" conaffinity="0" rgba="0.2 0.45 0.8 1"/>
    <default class="obstacle">
      <geom type="cylinder" contype="0" conaffinity="1" rgba="0.8 0.3 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <geom name="base" type="cylinder" size="0.04 0.02" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <body name="link1">
      <joint name="j1" range="-2.75 2.75"/>
      <geom name="link1" fromto="0 0 0 0.40 0 0"/>
      <body name="link2" pos="0.40 0 0">
        <joint name="j2" range="-2.55 2.55"/>
        <geom name="link2" fromto="0 0 0 0.32 0 0"/>
        <body name="link3" pos="0.32 0 0">
          <joint name="j3" range="-2.55 2.55"/>
          <geom name="link3" fromto="0 0 0 0.24 0 0"/>
          <site name="tip" pos="0.24 0 0" size="0.01"/>
        </body>
      </body>
    </body>
    <geom name="post1" class="obstacle" pos="0.50 0.30 0" size="0.07 0.05"/>
    <geom name="post2" class="obstacle" pos="-0.15 -0.62 0" size="0.08 0.05"/>
  </worldbody>
  <tendon>
    <fixed name="mix1"><joint joint="j1" coef="C11"/><joint joint="j2" coef="C12"/><joint joint="j3" coef="C13"/></fixed>
    <fixed name="mix2"><joint joint="j1" coef="C21"/><joint joint="j2" coef="C22"/><joint joint="j3" coef="C23"/></fixed>
    <fixed name="mix3"><joint joint="j1" coef="C31"/><joint joint="j2" coef="C32"/><joint joint="j3" coef="C33"/></fixed>
  </tendon>
  <actuator>
    <velocity name="servo1" tendon="mix1" kv="KV1"/>
    <velocity name="servo2" tendon="mix2" kv="KV2"/>
    <velocity name="servo3" tendon="mix3" kv="KV3"/>
  </actuator>
</mujoco>
