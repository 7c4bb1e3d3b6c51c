//! A gRPC channel to the server with the robot's bearer token attached,
//! over TLS for `https://` URLs.
//!
//! `https://` verifies the server against the CA given with [`Tls`] (e.g. a
//! fleet's private CA) or, without one, the public web PKI roots. `http://`
//! is plaintext: meant for loopback, where the server allows it by default.

use std::path::{Path, PathBuf};

use parl_proto::paging::all_pages;
use parl_proto::v1::{self as pb, admin_client::AdminClient, parl_client::ParlClient};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

/// Largest gRPC message accepted: a 1 MiB chunk plus framing.
const MAX_MESSAGE_BYTES: usize = parl_proto::MAX_CHUNK_BYTES + 64 * 1024;

/// Why a connection could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ConnectionError {
    /// The URL is not a valid endpoint.
    #[error("server URL {url}: {source}")]
    Url {
        /// The URL.
        url: String,
        /// Why.
        source: tonic::transport::Error,
    },
    /// The server is unreachable.
    #[error("connecting to {url}: {source}")]
    Connect {
        /// The URL.
        url: String,
        /// Why.
        source: tonic::transport::Error,
    },
    /// The token cannot be sent as metadata.
    #[error("token is not valid ASCII metadata")]
    BadToken,
    /// The CA file could not be read or holds no certificate.
    #[error("CA certificate {path}: {problem}")]
    Ca {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// A CA was given for a plaintext URL: refused rather than ignored, so a
    /// typo in the scheme cannot silently drop TLS.
    #[error("a CA certificate was given but {url} is plaintext: use https://")]
    CaForPlaintext {
        /// The URL.
        url: String,
    },
}

/// How to verify the server's TLS certificate.
#[derive(Debug, Clone)]
pub struct Tls {
    ca_pem: Vec<u8>,
    domain: Option<String>,
}

impl Tls {
    /// Trust the CA certificate(s) in this PEM file.
    pub fn from_ca_file(path: &Path) -> Result<Self, ConnectionError> {
        let ca_pem = std::fs::read(path).map_err(|e| ConnectionError::Ca {
            path: path.to_owned(),
            problem: e.to_string(),
        })?;
        if !String::from_utf8_lossy(&ca_pem).contains("-----BEGIN CERTIFICATE-----") {
            return Err(ConnectionError::Ca {
                path: path.to_owned(),
                problem: "no PEM CERTIFICATE block".into(),
            });
        }
        Ok(Self::from_ca_pem(ca_pem))
    }

    /// Trust the CA certificate(s) in these PEM bytes.
    pub fn from_ca_pem(ca_pem: impl Into<Vec<u8>>) -> Self {
        Self {
            ca_pem: ca_pem.into(),
            domain: None,
        }
    }

    /// Verify the certificate against `domain` instead of the URL's host
    /// (for a server reached by an address its certificate does not name).
    pub fn with_domain(mut self, domain: impl Into<String>) -> Self {
        self.domain = Some(domain.into());
        self
    }

    fn client_config(&self) -> ClientTlsConfig {
        let config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca_pem));
        match &self.domain {
            Some(domain) => config.domain_name(domain.clone()),
            None => config,
        }
    }
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Debug, Clone)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert(parl_proto::AUTHORIZATION, value.clone());
        }
        Ok(request)
    }
}

/// The robot client type.
pub type RobotClient = ParlClient<InterceptedService<Channel, BearerToken>>;
/// The operator client type.
pub type OperatorClient = AdminClient<InterceptedService<Channel, BearerToken>>;

/// An open channel and the token to use on it.
#[derive(Debug, Clone)]
pub struct Connection {
    channel: Channel,
    token: BearerToken,
}

impl Connection {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`); `token` may be
    /// `None` for `Register`. An `https://` URL is verified against the
    /// public web PKI roots; use [`Connection::connect_with`] for a private CA.
    pub async fn connect(url: &str, token: Option<&str>) -> Result<Self, ConnectionError> {
        Self::connect_with(url, token, None).await
    }

    /// Connects to `url`, verifying an `https://` server against `tls`'s CA
    /// when given (the public web PKI roots otherwise). A CA with an
    /// `http://` URL is an error.
    pub async fn connect_with(
        url: &str,
        token: Option<&str>,
        tls: Option<&Tls>,
    ) -> Result<Self, ConnectionError> {
        let bad_url = |source| ConnectionError::Url {
            url: url.to_owned(),
            source,
        };
        let mut endpoint = Endpoint::from_shared(url.to_owned()).map_err(bad_url)?;
        let https = endpoint.uri().scheme_str() == Some("https");
        match (tls, https) {
            (Some(tls), true) => {
                endpoint = endpoint.tls_config(tls.client_config()).map_err(bad_url)?;
            }
            (Some(_), false) => {
                return Err(ConnectionError::CaForPlaintext {
                    url: url.to_owned(),
                });
            }
            (None, true) => {
                endpoint = endpoint
                    .tls_config(ClientTlsConfig::new().with_enabled_roots())
                    .map_err(bad_url)?;
            }
            (None, false) => {}
        }
        let endpoint = endpoint
            .initial_stream_window_size(Some(2 << 20))
            .initial_connection_window_size(Some(4 << 20))
            .tcp_nodelay(true);
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| ConnectionError::Connect {
                url: url.to_owned(),
                source,
            })?;
        Self::from_channel(channel, token)
    }

    /// Wraps an existing channel.
    pub fn from_channel(channel: Channel, token: Option<&str>) -> Result<Self, ConnectionError> {
        let token = match token {
            Some(token) => Some(
                format!("Bearer {token}")
                    .parse()
                    .map_err(|_| ConnectionError::BadToken)?,
            ),
            None => None,
        };
        Ok(Self {
            channel,
            token: BearerToken(token),
        })
    }

    /// The same channel with another token.
    pub fn with_token(&self, token: &str) -> Result<Self, ConnectionError> {
        Self::from_channel(self.channel.clone(), Some(token))
    }

    /// A `parl.v1.Parl` client.
    pub fn robot(&self) -> RobotClient {
        ParlClient::with_interceptor(self.channel.clone(), self.token.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    /// `Parl.Register` with the fleet's enrollment key: the new robot's id
    /// and bearer token (shown once; the server keeps only its hash). Needs
    /// no token, so an anonymous connection will do.
    pub async fn register(
        &self,
        enrollment_key: &str,
        name: &str,
    ) -> Result<pb::RegisterResponse, Status> {
        let request = pb::RegisterRequest {
            enrollment_key: enrollment_key.to_owned(),
            name: name.to_owned(),
        };
        Ok(self.robot().register(request).await?.into_inner())
    }

    /// A `parl.v1.Admin` client (the token must be the admin token).
    pub fn operator(&self) -> OperatorClient {
        AdminClient::with_interceptor(self.channel.clone(), self.token.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    /// `Admin.ListArtifacts`, every page: the references of round
    /// `round_id` (0: every round) of `kind` (`Unspecified`: every kind).
    pub async fn operator_artifacts(
        &self,
        round_id: u64,
        kind: pb::ArtifactKind,
    ) -> Result<Vec<pb::ArtifactInfo>, Status> {
        let request = pb::ListArtifactsRequest {
            round_id,
            kind: kind as i32,
            ..Default::default()
        };
        all_pages(request, |r| {
            let mut admin = self.operator();
            async move { admin.list_artifacts(r).await }
        })
        .await
    }

    /// `Admin.ListWorkItems`, every page: the round's items, oldest first.
    pub async fn operator_work_items(&self, round_id: u64) -> Result<Vec<pb::WorkItem>, Status> {
        let request = pb::ListWorkItemsRequest {
            round_id,
            ..Default::default()
        };
        all_pages(request, |r| {
            let mut admin = self.operator();
            async move { admin.list_work_items(r).await }
        })
        .await
    }

    /// `Admin.ListRobots`, every page: every robot, by id.
    pub async fn operator_robots(&self) -> Result<Vec<pb::Robot>, Status> {
        all_pages(pb::ListRobotsRequest::default(), |r| {
            let mut admin = self.operator();
            async move { admin.list_robots(r).await }
        })
        .await
    }

    /// `Admin.ListRounds`, every page: every round, newest first.
    pub async fn operator_rounds(&self) -> Result<Vec<pb::Round>, Status> {
        all_pages(pb::ListRoundsRequest::default(), |r| {
            let mut admin = self.operator();
            async move { admin.list_rounds(r).await }
        })
        .await
    }
}
