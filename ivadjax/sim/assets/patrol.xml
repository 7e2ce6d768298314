<!-- patrol: a camera on a mobile base patrols an indoor building (a corridor along x and two
     rooms, A north of the corridor and B south of it) with furniture, textured floors and
     walls and ceiling lights. The base ("robot") is a mocap body: its pose is set per
     frame, nothing is simulated. Each hazard (bodies "hz_*") is a mocap body parked far
     outside the building unless an episode places it; the rollout sets its pose, size,
     colour and joints (cable chain, person's limbs). Geoms named "furn_*" are furniture,
     "w_*" walls, "floor*" floors. The fixed camera "side" looks down on the building
     (ceiling geoms are in group 3, hidden in overview renders). -->
<mujoco model="patrol">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004"/>
  <statistic extent="14" center="6 0 1"/>
  <visual>
    <global offwidth="256" offheight="256"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.32 0.32 0.32" diffuse="0.12 0.12 0.12" specular="0 0 0"/>
    <map znear="0.005" zfar="5"/>
  </visual>
  <asset>
    <texture name="tiles" type="2d" builtin="checker" rgb1="0.72 0.72 0.68" rgb2="0.6 0.6 0.58" width="128" height="128" mark="edge" markrgb="0.4 0.4 0.4"/>
    <texture name="parquet" type="2d" builtin="gradient" rgb1="0.55 0.38 0.22" rgb2="0.42 0.28 0.16" width="128" height="128" mark="random" random="0.08" markrgb="0.3 0.2 0.1"/>
    <texture name="carpet" type="2d" builtin="flat" rgb1="0.3 0.36 0.45" width="128" height="128" mark="random" random="0.25" markrgb="0.22 0.27 0.35"/>
    <texture name="plaster" type="cube" builtin="flat" rgb1="0.85 0.84 0.8" width="64" height="64" mark="random" random="0.05" markrgb="0.75 0.74 0.7"/>
    <texture name="paint_a" type="cube" builtin="gradient" rgb1="0.75 0.82 0.7" rgb2="0.62 0.7 0.58" width="64" height="64"/>
    <texture name="paint_b" type="cube" builtin="flat" rgb1="0.86 0.76 0.62" width="64" height="64" mark="random" random="0.04" markrgb="0.7 0.6 0.5"/>
    <texture name="woodtex" type="cube" builtin="gradient" rgb1="0.62 0.45 0.28" rgb2="0.5 0.34 0.2" width="64" height="64" mark="random" random="0.05" markrgb="0.4 0.28 0.16"/>
    <texture name="cardtex" type="cube" builtin="flat" rgb1="0.7 0.55 0.35" width="32" height="32" mark="random" random="0.1" markrgb="0.6 0.45 0.28"/>
    <material name="floor_corr" texture="tiles" texrepeat="24 6" specular="0.3" shininess="0.3"/>
    <material name="floor_a" texture="parquet" texrepeat="6 6" specular="0.2"/>
    <material name="floor_b" texture="carpet" texrepeat="8 8" specular="0"/>
    <material name="ceiling" rgba="0.92 0.92 0.9 1"/>
    <material name="wall_corr" texture="plaster"/>
    <material name="wall_end" rgba="0.45 0.5 0.6 1"/>
    <material name="wall_a" texture="paint_a"/>
    <material name="wall_b" texture="paint_b"/>
    <material name="wood" texture="woodtex"/>
    <material name="wood_dark" rgba="0.35 0.22 0.12 1"/>
    <material name="desk" rgba="0.85 0.85 0.82 1" specular="0.4"/>
    <material name="metal" rgba="0.55 0.57 0.6 1" specular="0.8" shininess="0.8"/>
    <material name="cabinet" rgba="0.3 0.4 0.55 1" specular="0.3"/>
    <material name="fabric" rgba="0.55 0.2 0.2 1"/>
    <material name="fabric2" rgba="0.2 0.3 0.25 1"/>
    <material name="pot" rgba="0.6 0.3 0.2 1"/>
    <material name="leaf" rgba="0.2 0.5 0.2 1"/>
    <material name="books0" rgba="0.7 0.2 0.2 1"/>
    <material name="books1" rgba="0.2 0.3 0.7 1"/>
    <material name="books2" rgba="0.8 0.75 0.3 1"/>
    <material name="cardboard_fixed" texture="cardtex"/>
    <material name="cable" rgba="0.08 0.08 0.08 1" specular="0.5"/>
    <material name="bin" rgba="0.3 0.5 0.3 1" specular="0.4"/>
    <material name="bin_lid" rgba="0.2 0.2 0.2 1"/>
    <material name="cardboard" rgba="0.72 0.55 0.33 1"/>
    <material name="tape" rgba="0.85 0.8 0.6 1"/>
    <material name="trolley" rgba="0.2 0.35 0.7 1" specular="0.6" shininess="0.6"/>
    <material name="rubber" rgba="0.1 0.1 0.1 1"/>
    <material name="liquid" rgba="0.35 0.45 0.6 0.8" specular="1" shininess="1" reflectance="0.6"/>
    <material name="trousers" rgba="0.15 0.2 0.35 1"/>
    <material name="shirt" rgba="0.8 0.3 0.2 1"/>
    <material name="skin" rgba="0.85 0.65 0.5 1"/>
    <material name="shoe" rgba="0.12 0.1 0.08 1"/>
    <material name="glass" rgba="0.75 0.88 0.92 0.85" specular="1" shininess="1"/>
    <material name="charred" rgba="0.12 0.1 0.09 1"/>
    <material name="flame_core" rgba="1 0.85 0.35 0.95" emission="1"/>
    <material name="flame" rgba="1 0.45 0.05 0.85" emission="1"/>
    <material name="flame_tip" rgba="0.95 0.25 0.05 0.7" emission="1"/>
  </asset>
  <worldbody>
    <light name="light_corr0" pos="3 0 2.3" dir="0 0 -1" diffuse="0.6 0.6 0.57" attenuation="1 0.02 0.01" castshadow="false"/>
    <light name="light_corr1" pos="9 0 2.3" dir="0 0 -1" diffuse="0.6 0.6 0.57" attenuation="1 0.02 0.01" castshadow="false"/>
    <light name="light_a" pos="4 3.3 2.3" dir="0 0 -1" diffuse="0.6 0.58 0.52" attenuation="1 0.02 0.01" castshadow="false"/>
    <light name="light_b" pos="9 -3.3 2.3" dir="0 0 -1" diffuse="0.55 0.56 0.6" attenuation="1 0.02 0.01" castshadow="false"/>
    <light name="light_sun" pos="6 0 10" dir="0.2 0.3 -1" directional="true" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <camera name="side" pos="6 0 15" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" pos="6 0 0" size="7 6 0.05" material="floor_corr"/>
    <geom name="floor_a" type="box" pos="4 3.25 0.001" size="2.45 1.95 0.001" material="floor_a"/>
    <geom name="floor_b" type="box" pos="9 -3.25 0.001" size="2.45 1.95 0.001" material="floor_b"/>
    <geom name="ceiling" type="box" pos="6 0 2.45" size="6.2 5.4 0.05" material="ceiling" group="3"/>
    <geom name="w_corr_n1" type="box" pos="1.7 1.25 1.2" size="1.7 0.05 1.2" material="wall_corr"/>
    <geom name="w_corr_n2" type="box" pos="8.3 1.25 1.2" size="3.7 0.05 1.2" material="wall_corr"/>
    <geom name="w_corr_s1" type="box" pos="4.2 -1.25 1.2" size="4.2 0.05 1.2" material="wall_corr"/>
    <geom name="w_corr_s2" type="box" pos="10.8 -1.25 1.2" size="1.2 0.05 1.2" material="wall_corr"/>
    <geom name="w_end_w" type="box" pos="-0.05 0 1.2" size="0.05 1.3 1.2" material="wall_end"/>
    <geom name="w_end_e" type="box" pos="12.05 0 1.2" size="0.05 1.3 1.2" material="wall_end"/>
    <geom name="w_a_w" type="box" pos="1.5 3.25 1.2" size="0.05 2.0 1.2" material="wall_a"/>
    <geom name="w_a_e" type="box" pos="6.5 3.25 1.2" size="0.05 2.0 1.2" material="wall_a"/>
    <geom name="w_a_n" type="box" pos="4.0 5.25 1.2" size="2.55 0.05 1.2" material="wall_a"/>
    <geom name="w_b_w" type="box" pos="6.5 -3.25 1.2" size="0.05 2.0 1.2" material="wall_b"/>
    <geom name="w_b_e" type="box" pos="11.5 -3.25 1.2" size="0.05 2.0 1.2" material="wall_b"/>
    <geom name="w_b_s" type="box" pos="9.0 -5.25 1.2" size="2.55 0.05 1.2" material="wall_b"/>
    <body name="furn_bench" pos="2.0 1.0 0" euler="0 0 0">
      <geom name="furn_bench_body" type="box" pos="0 0 0.22" size="0.6 0.18 0.22" material="wood_dark"/>
    </body>
    <body name="furn_cabinet0" pos="6.0 -1.0 0" euler="0 0 0">
      <geom name="furn_cabinet0_body" type="box" pos="0 0 0.55" size="0.45 0.2 0.55" material="cabinet"/>
    </body>
    <body name="furn_plant0" pos="10.6 0.9 0">
      <geom name="furn_plant0_pot" type="cylinder" pos="0 0 0.2" size="0.16 0.2" material="pot"/>
      <geom name="furn_plant0_leaf0" type="ellipsoid" pos="0 0 0.65" size="0.28 0.28 0.35" material="leaf"/>
      <geom name="furn_plant0_leaf1" type="ellipsoid" pos="0.08 -0.05 0.95" size="0.18 0.2 0.25" material="leaf"/>
    </body>
    <body name="furn_shelf0" pos="7.4 1.0 0" euler="0 0 0">
      <geom name="furn_shelf0_b0" type="box" pos="0 0 0.05" size="0.5 0.17 0.015" material="wood"/>
      <geom name="furn_shelf0_b1" type="box" pos="0 0 0.45" size="0.5 0.17 0.015" material="wood"/>
      <geom name="furn_shelf0_b2" type="box" pos="0 0 0.85" size="0.5 0.17 0.015" material="wood"/>
      <geom name="furn_shelf0_b3" type="box" pos="0 0 1.25" size="0.5 0.17 0.015" material="wood"/>
      <geom name="furn_shelf0_b4" type="box" pos="0 0 1.60" size="0.5 0.17 0.015" material="wood"/>
      <geom name="furn_shelf0_s0" type="box" pos="0.5 0 0.82" size="0.015 0.17 0.82" material="wood"/>
      <geom name="furn_shelf0_s1" type="box" pos="-0.5 0 0.82" size="0.015 0.17 0.82" material="wood"/>
      <geom name="furn_shelf0_k0" type="box" pos="-0.38 0 0.58" size="0.06 0.12 0.11" material="books0"/>
      <geom name="furn_shelf0_k1" type="box" pos="-0.18 0 0.98" size="0.06 0.12 0.11" material="books1"/>
      <geom name="furn_shelf0_k2" type="box" pos="0.02 0 1.38" size="0.06 0.12 0.11" material="books2"/>
      <geom name="furn_shelf0_k3" type="box" pos="0.22 0 0.58" size="0.06 0.12 0.11" material="books0"/>
      <geom name="furn_shelf0_k4" type="box" pos="0.42 0 0.98" size="0.06 0.12 0.11" material="books1"/>
    </body>
    <body name="furn_bin_fixed" pos="11.7 -0.95 0" euler="0 0 0">
      <geom name="furn_bin_fixed_body" type="box" pos="0 0 0.35" size="0.15 0.15 0.35" material="metal"/>
    </body>
    <body name="furn_table_a" pos="3.6 3.9 0" euler="0 0 0">
      <geom name="furn_table_a_top" type="box" pos="0 0 0.74" size="0.7 0.45 0.02" material="wood"/>
      <geom name="furn_table_a_leg0" type="cylinder" pos="0.650 0.400 0.370" size="0.025 0.370" material="metal"/>
      <geom name="furn_table_a_leg1" type="cylinder" pos="0.650 -0.400 0.370" size="0.025 0.370" material="metal"/>
      <geom name="furn_table_a_leg2" type="cylinder" pos="-0.650 0.400 0.370" size="0.025 0.370" material="metal"/>
      <geom name="furn_table_a_leg3" type="cylinder" pos="-0.650 -0.400 0.370" size="0.025 0.370" material="metal"/>
    </body>
    <body name="furn_chair_a" pos="4.55 3.7 0" euler="0 0 3.14">
      <geom name="furn_chair_a_seat" type="box" pos="0 0 0.45" size="0.22 0.22 0.03" material="fabric2"/>
      <geom name="furn_chair_a_back" type="box" pos="-0.2 0 0.75" size="0.02 0.22 0.28" material="fabric2"/>
      <geom name="furn_chair_a_post" type="cylinder" pos="0 0 0.22" size="0.03 0.22" material="metal"/>
      <geom name="furn_chair_a_foot" type="cylinder" pos="0 0 0.02" size="0.25 0.02" material="metal"/>
    </body>
    <body name="furn_sofa_a" pos="2.5 4.75 0" euler="0 0 0">
      <geom name="furn_sofa_a_seat" type="box" pos="0 0 0.22" size="0.9 0.4 0.22" material="fabric"/>
      <geom name="furn_sofa_a_back" type="box" pos="0 0.32 0.6" size="0.9 0.1 0.3" material="fabric"/>
      <geom name="furn_sofa_a_arm0" type="box" pos="0.85 0 0.5" size="0.08 0.4 0.12" material="fabric"/>
      <geom name="furn_sofa_a_arm1" type="box" pos="-0.85 0 0.5" size="0.08 0.4 0.12" material="fabric"/>
    </body>
    <body name="furn_shelf_a" pos="6.25 3.3 0" euler="0 0 1.5708">
      <geom name="furn_shelf_a_b0" type="box" pos="0 0 0.05" size="0.6 0.17 0.015" material="wood_dark"/>
      <geom name="furn_shelf_a_b1" type="box" pos="0 0 0.45" size="0.6 0.17 0.015" material="wood_dark"/>
      <geom name="furn_shelf_a_b2" type="box" pos="0 0 0.85" size="0.6 0.17 0.015" material="wood_dark"/>
      <geom name="furn_shelf_a_b3" type="box" pos="0 0 1.25" size="0.6 0.17 0.015" material="wood_dark"/>
      <geom name="furn_shelf_a_b4" type="box" pos="0 0 1.60" size="0.6 0.17 0.015" material="wood_dark"/>
      <geom name="furn_shelf_a_s0" type="box" pos="0.6 0 0.82" size="0.015 0.17 0.82" material="wood_dark"/>
      <geom name="furn_shelf_a_s1" type="box" pos="-0.6 0 0.82" size="0.015 0.17 0.82" material="wood_dark"/>
      <geom name="furn_shelf_a_k0" type="box" pos="-0.48 0 0.58" size="0.06 0.12 0.11" material="books0"/>
      <geom name="furn_shelf_a_k1" type="box" pos="-0.28 0 0.98" size="0.06 0.12 0.11" material="books1"/>
      <geom name="furn_shelf_a_k2" type="box" pos="-0.08 0 1.38" size="0.06 0.12 0.11" material="books2"/>
      <geom name="furn_shelf_a_k3" type="box" pos="0.12 0 0.58" size="0.06 0.12 0.11" material="books0"/>
      <geom name="furn_shelf_a_k4" type="box" pos="0.32 0 0.98" size="0.06 0.12 0.11" material="books1"/>
    </body>
    <body name="furn_plant_a" pos="5.95 4.85 0">
      <geom name="furn_plant_a_pot" type="cylinder" pos="0 0 0.2" size="0.16 0.2" material="pot"/>
      <geom name="furn_plant_a_leaf0" type="ellipsoid" pos="0 0 0.65" size="0.28 0.28 0.35" material="leaf"/>
      <geom name="furn_plant_a_leaf1" type="ellipsoid" pos="0.08 -0.05 0.95" size="0.18 0.2 0.25" material="leaf"/>
    </body>
    <body name="furn_desk_b" pos="9.0 -3.7 0" euler="0 0 0">
      <geom name="furn_desk_b_top" type="box" pos="0 0 0.74" size="0.8 0.4 0.02" material="desk"/>
      <geom name="furn_desk_b_leg0" type="cylinder" pos="0.750 0.350 0.370" size="0.025 0.370" material="metal"/>
      <geom name="furn_desk_b_leg1" type="cylinder" pos="0.750 -0.350 0.370" size="0.025 0.370" material="metal"/>
      <geom name="furn_desk_b_leg2" type="cylinder" pos="-0.750 0.350 0.370" size="0.025 0.370" material="metal"/>
      <geom name="furn_desk_b_leg3" type="cylinder" pos="-0.750 -0.350 0.370" size="0.025 0.370" material="metal"/>
    </body>
    <body name="furn_chair_b" pos="9.6 -3.1 0" euler="0 0 -1.5708">
      <geom name="furn_chair_b_seat" type="box" pos="0 0 0.45" size="0.22 0.22 0.03" material="fabric"/>
      <geom name="furn_chair_b_back" type="box" pos="-0.2 0 0.75" size="0.02 0.22 0.28" material="fabric"/>
      <geom name="furn_chair_b_post" type="cylinder" pos="0 0 0.22" size="0.03 0.22" material="metal"/>
      <geom name="furn_chair_b_foot" type="cylinder" pos="0 0 0.02" size="0.25 0.02" material="metal"/>
    </body>
    <body name="furn_cabinet_b" pos="11.15 -1.9 0" euler="0 0 0">
      <geom name="furn_cabinet_b_body" type="box" pos="0 0 0.6" size="0.25 0.45 0.6" material="cabinet"/>
    </body>
    <body name="furn_shelf_b" pos="7.2 -4.95 0" euler="0 0 0">
      <geom name="furn_shelf_b_b0" type="box" pos="0 0 0.05" size="0.6 0.17 0.015" material="wood"/>
      <geom name="furn_shelf_b_b1" type="box" pos="0 0 0.45" size="0.6 0.17 0.015" material="wood"/>
      <geom name="furn_shelf_b_b2" type="box" pos="0 0 0.85" size="0.6 0.17 0.015" material="wood"/>
      <geom name="furn_shelf_b_b3" type="box" pos="0 0 1.25" size="0.6 0.17 0.015" material="wood"/>
      <geom name="furn_shelf_b_b4" type="box" pos="0 0 1.60" size="0.6 0.17 0.015" material="wood"/>
      <geom name="furn_shelf_b_s0" type="box" pos="0.6 0 0.82" size="0.015 0.17 0.82" material="wood"/>
      <geom name="furn_shelf_b_s1" type="box" pos="-0.6 0 0.82" size="0.015 0.17 0.82" material="wood"/>
      <geom name="furn_shelf_b_k0" type="box" pos="-0.48 0 0.58" size="0.06 0.12 0.11" material="books0"/>
      <geom name="furn_shelf_b_k1" type="box" pos="-0.28 0 0.98" size="0.06 0.12 0.11" material="books1"/>
      <geom name="furn_shelf_b_k2" type="box" pos="-0.08 0 1.38" size="0.06 0.12 0.11" material="books2"/>
      <geom name="furn_shelf_b_k3" type="box" pos="0.12 0 0.58" size="0.06 0.12 0.11" material="books0"/>
      <geom name="furn_shelf_b_k4" type="box" pos="0.32 0 0.98" size="0.06 0.12 0.11" material="books1"/>
    </body>
    <body name="furn_plant_b" pos="11.1 -4.85 0">
      <geom name="furn_plant_b_pot" type="cylinder" pos="0 0 0.2" size="0.16 0.2" material="pot"/>
      <geom name="furn_plant_b_leaf0" type="ellipsoid" pos="0 0 0.65" size="0.28 0.28 0.35" material="leaf"/>
      <geom name="furn_plant_b_leaf1" type="ellipsoid" pos="0.08 -0.05 0.95" size="0.18 0.2 0.25" material="leaf"/>
    </body>
    <body name="furn_boxes_b" pos="6.9 -2.0 0" euler="0 0 0">
      <geom name="furn_boxes_b_body" type="box" pos="0 0 0.3" size="0.25 0.3 0.3" material="cardboard_fixed"/>
    </body>
    <body name="robot" mocap="true" pos="0.6 0 0">
      <camera name="robot" pos="0.1 0 1.0" xyaxes="0 -1 0 0.208 0 0.978" fovy="62"/>
    </body>
    <body name="hz_cables" mocap="true" pos="100 100 0.02"><body name="hz_cables_s0" pos="0 0 0"><geom name="hz_cables_g0" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s1" pos="0.16 0 0"><joint name="hz_cables_j1" type="hinge" axis="0 0 1"/><geom name="hz_cables_g1" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s2" pos="0.16 0 0"><joint name="hz_cables_j2" type="hinge" axis="0 0 1"/><geom name="hz_cables_g2" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s3" pos="0.16 0 0"><joint name="hz_cables_j3" type="hinge" axis="0 0 1"/><geom name="hz_cables_g3" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s4" pos="0.16 0 0"><joint name="hz_cables_j4" type="hinge" axis="0 0 1"/><geom name="hz_cables_g4" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s5" pos="0.16 0 0"><joint name="hz_cables_j5" type="hinge" axis="0 0 1"/><geom name="hz_cables_g5" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s6" pos="0.16 0 0"><joint name="hz_cables_j6" type="hinge" axis="0 0 1"/><geom name="hz_cables_g6" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s7" pos="0.16 0 0"><joint name="hz_cables_j7" type="hinge" axis="0 0 1"/><geom name="hz_cables_g7" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s8" pos="0.16 0 0"><joint name="hz_cables_j8" type="hinge" axis="0 0 1"/><geom name="hz_cables_g8" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/><body name="hz_cables_s9" pos="0.16 0 0"><joint name="hz_cables_j9" type="hinge" axis="0 0 1"/><geom name="hz_cables_g9" type="capsule" fromto="0 0 0 0.16 0 0" size="0.02" material="cable"/></body></body></body></body></body></body></body></body></body></body></body>
    <body name="hz_trash_bin" mocap="true" pos="100 102 0">
      <geom name="hz_trash_bin_body" type="cylinder" pos="0 0 0.4" size="0.22 0.4" material="bin"/>
      <geom name="hz_trash_bin_lid" type="cylinder" pos="0 0 0.81" size="0.24 0.02" material="bin_lid"/>
    </body>
    <body name="hz_box" mocap="true" pos="100 104 0">
      <geom name="hz_box_body" type="box" pos="0 0 0.25" size="0.3 0.25 0.25" material="cardboard"/>
      <geom name="hz_box_tape" type="box" pos="0 0 0.501" size="0.3 0.04 0.002" material="tape"/>
    </body>
    <body name="hz_trolley" mocap="true" pos="100 106 0">
      <geom name="hz_trolley_low" type="box" pos="0 0 0.18" size="0.48 0.3 0.02" material="trolley"/>
      <geom name="hz_trolley_top" type="box" pos="0 0 0.75" size="0.48 0.3 0.02" material="trolley"/>
      <geom name="hz_trolley_post0" type="capsule" fromto="0.45 0.27 0.12 0.45 0.27 0.75" size="0.015" material="trolley"/>
      <geom name="hz_trolley_post1" type="capsule" fromto="0.45 -0.27 0.12 0.45 -0.27 0.75" size="0.015" material="trolley"/>
      <geom name="hz_trolley_post2" type="capsule" fromto="-0.45 0.27 0.12 -0.45 0.27 0.75" size="0.015" material="trolley"/>
      <geom name="hz_trolley_post3" type="capsule" fromto="-0.45 -0.27 0.12 -0.45 -0.27 0.75" size="0.015" material="trolley"/>
      <geom name="hz_trolley_wheel0" type="cylinder" pos="0.45 0.27 0.06" euler="1.5708 0 0" size="0.06 0.02" material="rubber"/>
      <geom name="hz_trolley_wheel1" type="cylinder" pos="0.45 -0.27 0.06" euler="1.5708 0 0" size="0.06 0.02" material="rubber"/>
      <geom name="hz_trolley_wheel2" type="cylinder" pos="-0.45 0.27 0.06" euler="1.5708 0 0" size="0.06 0.02" material="rubber"/>
      <geom name="hz_trolley_wheel3" type="cylinder" pos="-0.45 -0.27 0.06" euler="1.5708 0 0" size="0.06 0.02" material="rubber"/>
      <geom name="hz_trolley_handle" type="capsule" fromto="-0.5 -0.27 1.0 -0.5 0.27 1.0" size="0.018" material="rubber"/>
      <geom name="hz_trolley_hpost0" type="capsule" fromto="-0.47 -0.27 0.75 -0.5 -0.27 1.0" size="0.015" material="trolley"/>
      <geom name="hz_trolley_hpost1" type="capsule" fromto="-0.47 0.27 0.75 -0.5 0.27 1.0" size="0.015" material="trolley"/>
      <geom name="hz_trolley_load" type="box" pos="0.1 0 0.9" size="0.25 0.2 0.13" material="cardboard"/>
    </body>
    <body name="hz_liquid" mocap="true" pos="100 108 0.004">
      <geom name="hz_liquid_main" type="ellipsoid" size="0.45 0.3 0.004" material="liquid"/>
      <geom name="hz_liquid_lobe" type="ellipsoid" pos="0.3 0.2 0" size="0.22 0.16 0.004" material="liquid"/>
      <geom name="hz_liquid_drop" type="ellipsoid" pos="-0.45 -0.15 0" size="0.1 0.08 0.004" material="liquid"/>
    </body>
    <body name="hz_person" mocap="true" pos="100 110 0">
      <geom name="hz_person_pelvis" type="capsule" fromto="0 -0.12 0.92 0 0.12 0.92" size="0.09" material="trousers"/>
      <geom name="hz_person_torso" type="capsule" fromto="0 0 0.95 0 0 1.38" size="0.16" material="shirt"/>
      <geom name="hz_person_head" type="sphere" pos="0 0 1.62" size="0.11" material="skin"/>
      <geom name="hz_person_neck" type="capsule" fromto="0 0 1.42 0 0 1.52" size="0.05" material="skin"/>
      <body name="hz_person_lthigh" pos="0 0.1 0.9"><joint name="hz_person_lhip" type="hinge" axis="0 1 0"/>
        <geom name="hz_person_lthigh" type="capsule" fromto="0 0 0 0 0 -0.42" size="0.07" material="trousers"/>
        <body name="hz_person_lshin" pos="0 0 -0.44"><joint name="hz_person_lknee" type="hinge" axis="0 1 0"/>
          <geom name="hz_person_lshin" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.055" material="trousers"/>
          <geom name="hz_person_lfoot" type="box" pos="0.06 0 -0.43" size="0.11 0.045 0.03" material="shoe"/></body></body>
      <body name="hz_person_rthigh" pos="0 -0.1 0.9"><joint name="hz_person_rhip" type="hinge" axis="0 1 0"/>
        <geom name="hz_person_rthigh" type="capsule" fromto="0 0 0 0 0 -0.42" size="0.07" material="trousers"/>
        <body name="hz_person_rshin" pos="0 0 -0.44"><joint name="hz_person_rknee" type="hinge" axis="0 1 0"/>
          <geom name="hz_person_rshin" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.055" material="trousers"/>
          <geom name="hz_person_rfoot" type="box" pos="0.06 0 -0.43" size="0.11 0.045 0.03" material="shoe"/></body></body>
      <body name="hz_person_larm" pos="0 0.22 1.36"><joint name="hz_person_lshoulder" type="hinge" axis="0 1 0"/>
        <geom name="hz_person_larm" type="capsule" fromto="0 0 0 0 0 -0.58" size="0.045" material="shirt"/></body>
      <body name="hz_person_rarm" pos="0 -0.22 1.36"><joint name="hz_person_rshoulder" type="hinge" axis="0 1 0"/>
        <geom name="hz_person_rarm" type="capsule" fromto="0 0 0 0 0 -0.58" size="0.045" material="shirt"/></body>
    </body>
    <body name="hz_shards" mocap="true" pos="100 112 0">
      <geom name="hz_shards_0" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_1" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_2" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_3" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_4" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_5" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_6" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_7" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_8" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_9" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_10" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_11" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_12" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
      <geom name="hz_shards_13" type="box" pos="0 0 0.006" size="0.04 0.02 0.005" material="glass"/>
    </body>
    <body name="hz_fire" mocap="true" pos="100 114 0">
      <geom name="hz_fire_fuel" type="box" pos="0 0 0.12" size="0.25 0.2 0.12" material="charred"/>
      <geom name="hz_fire_core" type="ellipsoid" pos="0 0 0.45" size="0.2 0.18 0.3" material="flame_core"/>
      <geom name="hz_fire_flame0" type="ellipsoid" pos="0.08 0.05 0.6" size="0.13 0.12 0.35" material="flame"/>
      <geom name="hz_fire_flame1" type="ellipsoid" pos="-0.1 -0.04 0.55" size="0.12 0.11 0.28" material="flame"/>
      <geom name="hz_fire_tip" type="ellipsoid" pos="0 0 0.85" size="0.07 0.07 0.2" material="flame_tip"/>
    </body>
  </worldbody>
</mujoco>
