# Monodepth2 trained on monocular + stereo (M+S): the stereo partner joins frames -1 and +1.
base: monodepth2_r18
name: monodepth2_ms_r18
data:
  stereo: true
