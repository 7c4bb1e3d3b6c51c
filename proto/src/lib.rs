//! PARL gRPC contract.
