<!-- A measured pBRDF sphere on a diffuse ground plane, lit by a point light
     and a uniform environment; the stokes integrator writes s0..s3.
     Parameters: bsdf (pbrdf or measured_polarized), table, alpha, spp, res,
     light (the point light's intensity), albedo (the ground's reflectance).
     The ids name the objects' parameters in mi.traverse (ball.bsdf.alpha_sample). -->
<scene version="3.0.0">
    <default name="bsdf" value="pbrdf"/>
    <default name="table" value="data/spectralon_lowres.pbsdf"/>
    <default name="alpha" value="0.6"/>
    <default name="spp" value="64"/>
    <default name="res" value="64"/>
    <default name="max_depth" value="4"/>
    <default name="light" value="12"/>
    <default name="albedo" value="0.4"/>

    <integrator type="stokes">
        <integrator type="path">
            <integer name="max_depth" value="$max_depth"/>
        </integrator>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="0, 1.2, 4.5" target="0, 0.1, 0" up="0, 1, 0"/>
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

    <shape type="sphere" id="ball">
        <point name="center" x="0" y="0.5" z="0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="$bsdf">
            <string name="filename" value="$table"/>
            <float name="alpha_sample" value="$alpha"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="ground">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="3"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="$albedo"/>
        </bsdf>
    </shape>

    <emitter type="point" id="light">
        <point name="position" x="2" y="3" z="2.5"/>
        <rgb name="intensity" value="$light"/>
    </emitter>

    <emitter type="constant" id="sky">
        <rgb name="radiance" value="0.3"/>
    </emitter>
</scene>
