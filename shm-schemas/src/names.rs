//! Service-name scheme: every samtm service instance `NAME` owns three iceoryx2 services.

/// Default instance name used by `samtm-service serve` and the clients.
pub const DEFAULT_NAME: &str = "default";

/// Request-response service carrying steps, health queries and session ends.
pub fn step_service(name: &str) -> String {
    format!("samtm/{name}/step")
}

/// Event service: clients notify it after sending a request (the service listens).
pub fn request_ready_event(name: &str) -> String {
    format!("samtm/{name}/request-ready")
}

/// Event service: the service notifies one client's listener after answering it.
pub fn response_ready_event(name: &str) -> String {
    format!("samtm/{name}/response-ready")
}

/// Node name of the service process of instance `name`. Clients look for a live node of this
/// name to tell whether the service process still runs (they never clean up dead nodes).
pub fn service_node(name: &str) -> String {
    format!("samtm-service-{name}")
}
