<!-- The measured pBRDF sphere on a polarizing plastic ground, seen through a
     linear polarizer in front of the camera, lit by a rectangular area light
     and an environment map (../data/sky.exr); the stokes integrator writes
     s0..s3. The polarizer's sheet faces away from the camera, so `angle` is
     its transmission axis counter-clockwise from the image's horizontal as
     the camera sees it: the AoLP of everything in the image
     (docs/POLARIZATION.md). Parameters: angle (degrees), table, spp, res. -->
<scene version="3.0.0">
    <default name="angle" value="0"/>
    <default name="table" value="../data/spectralon_lowres.pbsdf"/>
    <default name="spp" value="64"/>
    <default name="res" value="64"/>

    <integrator type="stokes">
        <integrator type="path">
            <integer name="max_depth" value="4"/>
        </integrator>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="0, 1.2, 4.5" target="0, 0.4, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <!-- 5 cm in front of the lens, across the whole field of view; a
         rectangle's normal is its local +z, which lookat points along the
         view, away from the camera. -->
    <shape type="rectangle" id="polarizer">
        <transform name="to_world">
            <scale value="0.1"/>
            <lookat origin="0, 1.19125, 4.45077" target="0, 0.4, 0" up="0, 1, 0"/>
        </transform>
        <bsdf type="polarizer">
            <float name="theta" value="$angle"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="ball">
        <point name="center" x="0" y="0.5" z="0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="pbrdf">
            <string name="filename" value="$table"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="ground">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="3"/>
        </transform>
        <bsdf type="pplastic">
            <rgb name="diffuse_reflectance" value="0.1, 0.1, 0.12"/>
            <float name="alpha" value="0.1"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.4"/>
            <lookat origin="-1.5, 3, -1" target="0, 0.5, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="20"/>
        </emitter>
    </shape>

    <emitter type="envmap" id="sky">
        <string name="filename" value="../data/sky.exr"/>
    </emitter>
</scene>
