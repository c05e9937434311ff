//! The closed-loop bench over gRPC (filled below).
