<annotation>
  <filename>s0059_y240_x0980.png</filename>
  <size>
    <width>300</width>
    <height>300</height>
    <depth>3</depth>
  </size>
</annotation>
