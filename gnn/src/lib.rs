//! CPML's graph neural networks in candle (issue 4, in progress): the fused GATv2 attention
//! kernel for complete voxel graphs ([`attention`]).
#![deny(missing_docs)]

pub mod attention;
