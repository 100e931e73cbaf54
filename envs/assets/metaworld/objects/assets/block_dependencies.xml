<mujocoinclude>
    <compiler angle="radian" inertiafromgeom="auto" inertiagrouprange="4 5"/>
    <asset>
        <texture name="T_block_wood" type="cube" file="../textures/wood4.png"/>

      <material name="block_col" rgba="0.3 0.3 1.0 0.5" shininess="0" specular="0"/>
      <material name="block_wood" texture="T_block_wood" shininess="1" reflectance=".7" specular=".5"/>
      <material name="block_red" rgba=".8 0 0 1" shininess=".2" reflectance=".2" specular=".5"/>

    </asset>
    <default>
      <default class="block_base">
          <joint armature="0.001" damping="2" limited="true"/>
          <geom conaffinity="0" contype="0" group="1" type="mesh"/>
          <position ctrllimited="true" ctrlrange="0 1.57"/>
          <default class="block_col">
              <geom conaffinity="1" condim="4" contype="1" group="4" material="block_col" solimp="0.99 0.99 0.01" solref="0.01 1"/>
          </default>
      </default>
    </default>

    <asset>
      <mesh file="../objects/meshes/block/block.stl" name="block"/>
    </asset>

</mujocoinclude>
