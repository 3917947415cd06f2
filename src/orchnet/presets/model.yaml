# model section per preset; keys are those of orchnet/settings/model.py
# tiny: seconds on a laptop CPU (tests, demo); quick: minutes; paper: the sizes of the paper (section IV-C).
# The paper's descriptor is 2048-d for PointNet and 512-d for ResNet50: with backbone=resnet50 set out_dim=512.
tiny:
  backbone: pointnet
  aggregator: orchnet
  num_points: 512
  out_dim: 32
  pointnet_mlp: [32, 64]
  local_dim: 64
  bev_size: 64
  bev_points: 256
  resnet_width: 16
  netvlad_clusters: 8
quick:
  backbone: pointnet
  aggregator: orchnet
  num_points: 4096
  out_dim: 256
  pointnet_mlp: [64, 128, 256]
  local_dim: 256
  bev_size: 256
  bev_points: 512
  resnet_width: 32
  netvlad_clusters: 32
paper:
  backbone: pointnet
  aggregator: orchnet
  num_points: 20000
  out_dim: 2048
  pointnet_mlp: [64, 64, 64, 128, 1024]
  local_dim: 512
  tnet: false
  bev_size: 256
  bev_points: 512
  resnet_width: 64
  netvlad_clusters: 64
