//! A gRPC channel to the server with the robot's bearer token attached.

use parl_proto::v1::{admin_client::AdminClient, parl_client::ParlClient};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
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
    /// `None` for `Register`.
    pub async fn connect(url: &str, token: Option<&str>) -> Result<Self, ConnectionError> {
        let endpoint = Endpoint::from_shared(url.to_owned())
            .map_err(|source| ConnectionError::Url {
                url: url.to_owned(),
                source,
            })?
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

    /// A `parl.v1.Admin` client (the token must be the admin token).
    pub fn operator(&self) -> OperatorClient {
        AdminClient::with_interceptor(self.channel.clone(), self.token.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }
}
