<annotation>
  <filename>s0053_y420_x0480.png</filename>
  <size>
    <width>300</width>
    <height>300</height>
    <depth>3</depth>
  </size>
</annotation>
