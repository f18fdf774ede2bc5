//! Point side: MiniPointNet, attentive aggregation, kNN point transformer and the two-level
//! point-proxy branch (spec §2.4).

mod attentive_aggregation;
mod conv_bn_relu_res1d;
mod knn_point_transformer;
mod mini_pointnet;
mod point_transformer;

pub use attentive_aggregation::{
    ConvReluConv1d, GroupPointTransformer, GroupPointTransformerConfig,
};
pub use conv_bn_relu_res1d::{
    ConvBn1d, ConvBnReluRes1d, ConvBnReluRes1dConfig, ConvBnReluResMain1d,
};
pub use knn_point_transformer::{KnnPointTransformer, KnnPointTransformerConfig, LinearReluLinear};
pub use mini_pointnet::{ConvBnAct1d, MiniPointNet, MiniPointNetConfig};
pub use point_transformer::{
    PointEmbeddings, PointEmbeddingsOutput, PointInput, PointTrace, PointTransformer,
    PointTransformerConfig, PointTransformerOutput, PointTransformerTrace,
};
