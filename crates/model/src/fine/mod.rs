//! The fine model (reference `FineI2P`, spec §2.6; the paper's §3.5–3.6 and Fig. 3) and the
//! test-time extraction (spec §5, Eq. 13–14).

mod extraction;
mod model;
pub mod sampling;

pub use extraction::{CountRule, Extraction, ExtractionInput, extract_correspondences};
pub use model::{
    CandidateTokens, Candidates, FINE_MASK_VALUE, FeatureTrace, FineFeatures, FineI2P,
    FineI2PConfig, FineInput, FineMatch, FineOutput, FineRequest, FineSampling, FineScoreMask,
    FineTrace, MatchTrace, SamplingReplay,
};
