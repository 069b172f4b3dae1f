<?xml version="1.0" encoding="UTF-8"?>
<!--
softrig's NeXus application definition: what softrig's HDF5 export writes
(protocols/export.py; docs/run-format.md, "Exports"). Not a NIAC definition: no NIAC one
covers compression tests on soft packings. The export names it in /entry/definition.

Check an exported file against it with nexusformat:
    nxvalidate -a docs/NXsoftrig.nxdl.xml RUN/data.h5
(tests/test_export_nexus.py does that for every exported file).
-->
<definition name="NXsoftrig" extends="NXobject" type="group"
    category="application"
    xmlns="http://definition.nexusformat.org/nxdl/3.1"
    xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
    xsi:schemaLocation="http://definition.nexusformat.org/nxdl/3.1 ../nxdl.xsd"
    >
    <symbols>
        <doc>The symbol(s) listed here will be used below to coordinate datasets with the same shape.</doc>
        <symbol name="nRows"><doc>number of recorded rows (samples or block means)</doc></symbol>
    </symbols>
    <doc>
        One softrig run: a compression protocol imposed on a packing of soft hydrogel
        particles, strain-controlled (a stage moves a plate, a load cell measures the force)
        or stress-controlled (a pressure controller imposes the stress, a camera measures the
        strain), with the live model's prediction. Every column of the run's data.bin is a
        field of the NXdata group, SI units.
    </doc>
    <group type="NXentry">
        <attribute name="default"><doc>"data"</doc></attribute>
        <field name="definition">
            <doc>the name of this definition</doc>
            <enumeration><item value="NXsoftrig"/></enumeration>
        </field>
        <field name="title"><doc>the protocol's title</doc></field>
        <field name="start_time" type="NX_DATE_TIME"/>
        <field name="end_time" type="NX_DATE_TIME" optional="true">
            <doc>absent when the run was interrupted (status "running" in metadata.json)</doc>
        </field>
        <field name="program_name">
            <attribute name="version"><doc>softrig's version</doc></attribute>
        </field>
        <group type="NXdata" name="data">
            <attribute name="signal">
                <doc>force under strain control, the measured strain under stress control</doc>
            </attribute>
            <attribute name="axes"><doc>"time"</doc></attribute>
            <field name="time" type="NX_FLOAT" units="NX_TIME">
                <doc>the rig clock</doc>
                <dimensions rank="1"><dim index="1" value="nRows"/></dimensions>
            </field>
            <field name="strain" type="NX_FLOAT" units="NX_DIMENSIONLESS">
                <doc>the measured strain</doc>
                <dimensions rank="1"><dim index="1" value="nRows"/></dimensions>
            </field>
            <field name="force" type="NX_FLOAT" units="NX_ANY">
                <doc>the force on the packing (N)</doc>
                <dimensions rank="1"><dim index="1" value="nRows"/></dimensions>
            </field>
            <field name="segment" type="NX_INT">
                <doc>the protocol step in force</doc>
                <dimensions rank="1"><dim index="1" value="nRows"/></dimensions>
            </field>
        </group>
        <group type="NXinstrument" name="instrument">
            <field name="name"><doc>the rig's name</doc></field>
            <group type="NXcollection" name="limits"><doc>the rig's safety limits</doc></group>
        </group>
        <group type="NXsample" name="sample">
            <field name="name"/>
            <field name="description"/>
        </group>
        <group type="NXcollection" name="protocol">
            <doc>the protocol as run (name, title, control, parameters, segments)</doc>
        </group>
        <group type="NXcollection" name="run">
            <doc>how the run ended (status, reason, summary, safe state) and the reader's warnings</doc>
            <field name="status"/>
        </group>
        <group type="NXnote" name="notes">
            <doc>the run's metadata.json, verbatim</doc>
            <field name="type"><enumeration><item value="application/json"/></enumeration></field>
            <field name="data"/>
        </group>
    </group>
</definition>
