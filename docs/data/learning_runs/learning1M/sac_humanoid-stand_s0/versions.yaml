packages:
  torch: 2.15.0
  torchrl: 0.15.0
  tensordict: 0.15.7
  numpy: 2.4.6
  mujoco: 4.2.0
  dm_control: 1.0.54
  gymnasium: 1.4.0
  myosuite: null
  hydra-core: 1.3.8
python: 3.11.7
platform: Linux-7.3.0-fc-v793-x86_64-with-glibc2.36
torch_threads: 1
torch_cuda_build: '13.2'
cuda_device: null
git_commit: 41e5c3b5cb96f3e42330142b39ec7cf90024a89d
git_dirty: false
