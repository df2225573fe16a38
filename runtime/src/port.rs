//! Type-erased iceoryx2 ports. An operator declares typed ports; the host opens them with the
//! generic functions here for its service type (`ipc` or `local`) and keeps them behind small
//! traits so that `Ctx` and the operator stay free of the transport's type parameters.

use core::marker::PhantomData;
use std::fmt::Debug;

use dexflow_schemas::{Header, Message, SliceMessage, Stamped, ZeroCopySend};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::static_config::message_type_details::TypeVariant;

use crate::clock::now_ns;

/// How a port's service is opened; every process of a graph computes the same values from the
/// graph file, so whichever process creates the service, the others can open it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EdgeParams {
    /// The pub/sub service name (the event service has the same name).
    pub service: String,
    /// Samples buffered per subscriber.
    pub buffer: usize,
    /// Subscribers the service admits (graph consumers plus room for tools).
    pub max_subscribers: usize,
    /// Publishers the service admits (one, plus one for a hot-swap standby).
    pub max_publishers: usize,
    /// For slice payloads: the largest slice a publisher loans.
    pub max_slice_len: usize,
}

/// Samples a subscriber may hold at once: the previous and the latest (so an operator can pick
/// the nearer of two frames, zero-copy) plus the one being received.
pub const BORROWED_SAMPLES: usize = 3;

/// A port could not be opened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PortError {
    /// The service exists with another payload type.
    #[error(
        "message type mismatch on `{service}`: this port has `{ours}`, the running service has `{theirs}`"
    )]
    TypeMismatch {
        /// Service name.
        service: String,
        /// This port's type.
        ours: String,
        /// The existing service's type.
        theirs: String,
    },
    /// Anything else iceoryx2 refused.
    #[error("cannot open `{service}` ({what}): {reason}")]
    Open {
        /// Service name.
        service: String,
        /// Which part (`publish-subscribe`, `event`, `publisher`, ...).
        what: &'static str,
        /// iceoryx2's error.
        reason: String,
    },
}

/// A raw view of a held sample, cast back to its type by the typed handle that declared the port.
#[derive(Debug, Clone, Copy)]
pub struct RawSample {
    /// The sample header.
    pub header: *const Header,
    /// The fixed-size message, or the slice message's header.
    pub fixed: *const u8,
    /// The slice elements (slice messages only).
    pub elements: *const u8,
    /// Number of slice elements.
    pub len: usize,
}

/// A subscriber with its wake-up listener and the sample it currently holds.
pub trait InputPort {
    /// Takes the next sample, if any, and holds it in place of the previous one.
    fn receive_one(&mut self) -> Result<bool, ReceiveFailure>;
    /// The held sample.
    fn held(&self) -> Option<RawSample>;
    /// The sample held before the current one (kept for latest-value inputs).
    fn previous(&self) -> Option<RawSample>;
    /// Releases the held sample.
    fn release(&mut self);
    /// Whether a sample is waiting (for spinning hosts).
    fn has_samples(&self) -> bool;
}

/// A receive failed (a publisher's segment could not be mapped, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReceiveFailure;

/// A publisher with its wake-up notifier.
pub trait OutputPort {
    /// Loans a sample of `len` elements (1 for fixed messages), lets `fill` write it (zeroed
    /// fixed part, elements as they are), lets `stamp` complete the header from what `fill` left,
    /// sets the publish stamp, sends and notifies.
    fn send(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(*mut u8, *mut u8, usize),
        stamp: &mut dyn FnMut(&mut Header),
    ) -> Result<(), SendFailure>;

    /// Connects subscribers that appeared since the last send and hands them the history (a
    /// hot-swap standby gets the latest value of a stream that has not published since it
    /// subscribed). Called with the statistics, off the step.
    fn connect_new_subscribers(&self);

    /// From now on, keep a non-zero publish stamp that `fill` / `stamp` wrote instead of
    /// stamping the send: a bridge republishing another host's sample keeps its header whole, so
    /// a reader's publish-to-receive latency spans the network.
    fn relay_publish_stamps(&mut self);
}

/// A send failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SendFailure {
    /// The slice is larger than the port's `max_slice_len`.
    TooLarge,
    /// iceoryx2 refused to loan or send.
    Transport,
}

/// Opens ports for one concrete message type on either backend.
pub trait PortKind: Send + Sync {
    /// The type name shown to users and checked on edges.
    fn type_name(&self) -> String;
    /// Whether the payload is a slice.
    fn is_slice(&self) -> bool;
    /// Opens an input on an ipc node.
    fn open_input_ipc(
        &self,
        node: &Node<ipc::Service>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError>;
    /// Opens an input on a local node.
    fn open_input_local(
        &self,
        node: &Node<local::Service>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError>;
    /// Opens an output on an ipc node.
    fn open_output_ipc(
        &self,
        node: &Node<ipc::Service>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError>;
    /// Opens an output on a local node.
    fn open_output_local(
        &self,
        node: &Node<local::Service>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError>;
}

/// The iceoryx2 service types a host can run on.
pub trait Transport: Service + 'static {
    /// Opens an input of `kind`.
    fn open_input(
        kind: &dyn PortKind,
        node: &Node<Self>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError>;
    /// Opens an output of `kind`.
    fn open_output(
        kind: &dyn PortKind,
        node: &Node<Self>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError>;
}

impl Transport for ipc::Service {
    fn open_input(
        k: &dyn PortKind,
        n: &Node<Self>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError> {
        k.open_input_ipc(n, p, queue)
    }
    fn open_output(
        k: &dyn PortKind,
        n: &Node<Self>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError> {
        k.open_output_ipc(n, p)
    }
}

impl Transport for local::Service {
    fn open_input(
        k: &dyn PortKind,
        n: &Node<Self>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError> {
        k.open_input_local(n, p, queue)
    }
    fn open_output(
        k: &dyn PortKind,
        n: &Node<Self>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError> {
        k.open_output_local(n, p)
    }
}

/// Port kind of a fixed-size message.
#[derive(Debug)]
pub struct FixedKind<M>(PhantomData<fn() -> M>);
/// Port kind of a slice message.
#[derive(Debug)]
pub struct SliceKind<M>(PhantomData<fn() -> M>);

impl<M> FixedKind<M> {
    /// The kind.
    pub fn new() -> Self {
        Self(PhantomData)
    }
}
impl<M> Default for FixedKind<M> {
    fn default() -> Self {
        Self::new()
    }
}
impl<M> SliceKind<M> {
    /// The kind.
    pub fn new() -> Self {
        Self(PhantomData)
    }
}
impl<M> Default for SliceKind<M> {
    fn default() -> Self {
        Self::new()
    }
}

fn service_name(p: &EdgeParams) -> Result<ServiceName, PortError> {
    ServiceName::new(&p.service).map_err(|e| PortError::Open {
        service: p.service.clone(),
        what: "service name",
        reason: format!("{e:?}"),
    })
}

fn open_err(p: &EdgeParams, what: &'static str, e: impl Debug) -> PortError {
    PortError::Open {
        service: p.service.clone(),
        what,
        reason: format!("{e:?}"),
    }
}

/// The type name of an existing pub/sub service, as `<user header>[<payload>]` for slices.
pub fn existing_type_name<S: Service>(
    name: &ServiceName,
    config: &iceoryx2::config::Config,
) -> Option<String> {
    let details = S::details(name, config, MessagingPattern::PublishSubscribe).ok()??;
    let iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(ps) =
        details.static_details.messaging_pattern()
    else {
        return None;
    };
    let t = ps.message_type_details();
    Some(match t.payload.variant() {
        TypeVariant::Dynamic => format!("{}[{}]", t.user_header.type_name(), t.payload.type_name()),
        TypeVariant::FixedSize => t.payload.type_name().to_string(),
    })
}

fn map_open_error<S: Service, E: Debug>(
    e: E,
    node: &Node<S>,
    p: &EdgeParams,
    ours: String,
) -> PortError {
    if format!("{e:?}").contains("IncompatibleTypes")
        && let Ok(name) = ServiceName::new(&p.service)
    {
        let theirs = existing_type_name::<S>(&name, node.config())
            .unwrap_or_else(|| "an unknown type".to_owned());
        return PortError::TypeMismatch {
            service: p.service.clone(),
            ours,
            theirs,
        };
    }
    open_err(p, "publish-subscribe", e)
}

/// Opens the event service that goes with a pub/sub edge (same name).
pub fn event_service<S: Service>(
    node: &Node<S>,
    name: &ServiceName,
    p: &EdgeParams,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, PortError> {
    node.service_builder(name)
        .event()
        .max_listeners(p.max_subscribers)
        .max_notifiers(p.max_publishers)
        .open_or_create()
        .map_err(|e| open_err(p, "event", e))
}

struct TypedInput<
    S: Service + 'static,
    P: IceoryxSend + Debug + ?Sized + 'static,
    U: Debug + ZeroCopySend + 'static,
> {
    subscriber: Subscriber<S, P, U>,
    held: Option<Sample<S, P, U>>,
    previous: Option<Sample<S, P, U>>,
}

struct TypedOutput<
    S: Service + 'static,
    P: IceoryxSend + Debug + ?Sized + 'static,
    U: Debug + ZeroCopySend + 'static,
> {
    publisher: Publisher<S, P, U>,
    notifier: Notifier<S>,
    max_len: usize,
    /// Keep the publish stamp the sample arrived with (a bridge relaying another host's sample).
    relay: bool,
}

fn open_fixed_input<S: Service + 'static, M: Message>(
    node: &Node<S>,
    p: &EdgeParams,
    queue: usize,
) -> Result<Box<dyn InputPort>, PortError> {
    let name = service_name(p)?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<M>()
        .enable_safe_overflow(true)
        .subscriber_max_borrowed_samples(BORROWED_SAMPLES)
        .subscriber_max_buffer_size(p.buffer)
        .history_size(1)
        .max_subscribers(p.max_subscribers)
        .max_publishers(p.max_publishers)
        .open_or_create()
        .map_err(|e| map_open_error(e, node, p, dexflow_schemas::message_type_name::<M>()))?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(queue.clamp(1, p.buffer))
        .create()
        .map_err(|e| open_err(p, "subscriber", e))?;
    Ok(Box::new(TypedInput::<S, M, ()> {
        subscriber,
        held: None,
        previous: None,
    }))
}

fn open_slice_input<S: Service + 'static, M: SliceMessage>(
    node: &Node<S>,
    p: &EdgeParams,
    queue: usize,
) -> Result<Box<dyn InputPort>, PortError> {
    let name = service_name(p)?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<[M::Element]>()
        .user_header::<M::Header>()
        .enable_safe_overflow(true)
        .subscriber_max_borrowed_samples(BORROWED_SAMPLES)
        .subscriber_max_buffer_size(p.buffer)
        .history_size(1)
        .max_subscribers(p.max_subscribers)
        .max_publishers(p.max_publishers)
        .open_or_create()
        .map_err(|e| map_open_error(e, node, p, dexflow_schemas::slice_message_type_name::<M>()))?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(queue.clamp(1, p.buffer))
        .create()
        .map_err(|e| open_err(p, "subscriber", e))?;
    Ok(Box::new(TypedInput::<S, [M::Element], M::Header> {
        subscriber,
        held: None,
        previous: None,
    }))
}

fn open_fixed_output<S: Service + 'static, M: Message>(
    node: &Node<S>,
    p: &EdgeParams,
) -> Result<Box<dyn OutputPort>, PortError> {
    let name = service_name(p)?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<M>()
        .enable_safe_overflow(true)
        .subscriber_max_borrowed_samples(BORROWED_SAMPLES)
        .subscriber_max_buffer_size(p.buffer)
        .history_size(1)
        .max_subscribers(p.max_subscribers)
        .max_publishers(p.max_publishers)
        .open_or_create()
        .map_err(|e| map_open_error(e, node, p, dexflow_schemas::message_type_name::<M>()))?;
    let publisher = service
        .publisher_builder()
        .create()
        .map_err(|e| open_err(p, "publisher", e))?;
    let notifier = event_service(node, &name, p)?
        .notifier_builder()
        .create()
        .map_err(|e| open_err(p, "notifier", e))?;
    Ok(Box::new(TypedOutput::<S, M, ()> {
        publisher,
        notifier,
        max_len: 1,
        relay: false,
    }))
}

fn open_slice_output<S: Service + 'static, M: SliceMessage>(
    node: &Node<S>,
    p: &EdgeParams,
) -> Result<Box<dyn OutputPort>, PortError> {
    let name = service_name(p)?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<[M::Element]>()
        .user_header::<M::Header>()
        .enable_safe_overflow(true)
        .subscriber_max_borrowed_samples(BORROWED_SAMPLES)
        .subscriber_max_buffer_size(p.buffer)
        .history_size(1)
        .max_subscribers(p.max_subscribers)
        .max_publishers(p.max_publishers)
        .open_or_create()
        .map_err(|e| map_open_error(e, node, p, dexflow_schemas::slice_message_type_name::<M>()))?;
    // A static segment: a publisher that grows its segment and exits before a subscriber maps the
    // new one can lose that sample (see LIBRARIES.md), so the graph fixes the largest slice.
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(p.max_slice_len.max(1))
        .allocation_strategy(AllocationStrategy::Static)
        .create()
        .map_err(|e| open_err(p, "publisher", e))?;
    let notifier = event_service(node, &name, p)?
        .notifier_builder()
        .create()
        .map_err(|e| open_err(p, "notifier", e))?;
    Ok(Box::new(TypedOutput::<S, [M::Element], M::Header> {
        publisher,
        notifier,
        max_len: p.max_slice_len.max(1),
        relay: false,
    }))
}

impl<S: Service + 'static, P, U> TypedInput<S, P, U>
where
    P: IceoryxSend + Debug + ?Sized + 'static,
    U: Debug + ZeroCopySend + 'static,
{
    fn take_next(
        &mut self,
        next: Result<Option<Sample<S, P, U>>, impl Debug>,
    ) -> Result<bool, ReceiveFailure> {
        match next {
            Ok(Some(s)) => {
                // The oldest goes first, so the subscriber never holds more than it may borrow.
                self.previous = self.held.take();
                self.held = Some(s);
                Ok(true)
            }
            Ok(None) => Ok(false),
            Err(_) => Err(ReceiveFailure),
        }
    }
}

fn fixed_raw<S: Service + 'static, M: Message>(s: &Sample<S, M, ()>) -> RawSample {
    let m: &M = s.payload();
    RawSample {
        header: m.header() as *const Header,
        fixed: m as *const M as *const u8,
        elements: core::ptr::null(),
        len: 1,
    }
}

fn slice_raw<S, E, U>(s: &Sample<S, [E], U>) -> RawSample
where
    S: Service + 'static,
    E: Debug + ZeroCopySend + 'static,
    U: Debug + ZeroCopySend + Stamped + 'static,
{
    let u: &U = s.user_header();
    let e: &[E] = s.payload();
    RawSample {
        header: u.header() as *const Header,
        fixed: u as *const U as *const u8,
        elements: e.as_ptr() as *const u8,
        len: e.len(),
    }
}

impl<S: Service + 'static, M: Message> InputPort for TypedInput<S, M, ()> {
    fn receive_one(&mut self) -> Result<bool, ReceiveFailure> {
        let next = self.subscriber.receive();
        self.take_next(next)
    }
    fn held(&self) -> Option<RawSample> {
        self.held.as_ref().map(fixed_raw::<S, M>)
    }
    fn previous(&self) -> Option<RawSample> {
        self.previous.as_ref().map(fixed_raw::<S, M>)
    }
    fn release(&mut self) {
        self.previous = None;
        self.held = None;
    }
    fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }
}

impl<S: Service + 'static, E, U> InputPort for TypedInput<S, [E], U>
where
    E: Debug + ZeroCopySend + 'static,
    U: Debug + ZeroCopySend + Stamped + 'static,
{
    fn receive_one(&mut self) -> Result<bool, ReceiveFailure> {
        let next = self.subscriber.receive();
        self.take_next(next)
    }
    fn held(&self) -> Option<RawSample> {
        self.held.as_ref().map(slice_raw::<S, E, U>)
    }
    fn previous(&self) -> Option<RawSample> {
        self.previous.as_ref().map(slice_raw::<S, E, U>)
    }
    fn release(&mut self) {
        self.previous = None;
        self.held = None;
    }
    fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }
}

impl<S: Service + 'static, M: Message> OutputPort for TypedOutput<S, M, ()> {
    fn send(
        &mut self,
        _len: usize,
        fill: &mut dyn FnMut(*mut u8, *mut u8, usize),
        stamp: &mut dyn FnMut(&mut Header),
    ) -> Result<(), SendFailure> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|_| SendFailure::Transport)?;
        let ptr = sample.payload_mut().as_mut_ptr();
        // SAFETY: `M: Plain`, so zero bytes are a valid `M`; `fill` then writes the fields.
        unsafe { core::ptr::write_bytes(ptr, 0, 1) };
        fill(ptr as *mut u8, core::ptr::null_mut(), 1);
        // SAFETY: initialised above.
        let mut sample = unsafe { sample.assume_init() };
        let h = sample.payload_mut().header_mut();
        stamp(h);
        if !self.relay || h.publish_ns == 0 {
            h.publish_ns = now_ns();
        }
        sample.send().map_err(|_| SendFailure::Transport)?;
        let _ = self.notifier.notify();
        Ok(())
    }
    fn connect_new_subscribers(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        let _ = self.publisher.update_connections();
    }
    fn relay_publish_stamps(&mut self) {
        self.relay = true;
    }
}

impl<S: Service + 'static, E, U> OutputPort for TypedOutput<S, [E], U>
where
    E: Debug + ZeroCopySend + dexflow_schemas::Plain + 'static,
    U: Debug + ZeroCopySend + Stamped + dexflow_schemas::Plain + Default + 'static,
{
    fn send(
        &mut self,
        len: usize,
        fill: &mut dyn FnMut(*mut u8, *mut u8, usize),
        stamp: &mut dyn FnMut(&mut Header),
    ) -> Result<(), SendFailure> {
        if len > self.max_len {
            return Err(SendFailure::TooLarge);
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|_| SendFailure::Transport)?;
        let uh: *mut U = sample.user_header_mut();
        // SAFETY: `U: Plain`; the user header is zeroed before the operator fills it.
        unsafe { core::ptr::write_bytes(uh, 0, 1) };
        let elems = sample.payload_mut().as_mut_ptr() as *mut u8;
        // The elements are not zeroed (an 8 MB frame would cost a millisecond): `E: Plain`, and the
        // shared-memory pages hold either zeros from the OS or bytes of earlier samples, so every
        // element is some valid value; the operator overwrites what it publishes.
        fill(uh as *mut u8, elems, len);
        // SAFETY: see above: every element holds a valid `E`.
        let mut sample = unsafe { sample.assume_init() };
        let h = sample.user_header_mut().header_mut();
        stamp(h);
        if !self.relay || h.publish_ns == 0 {
            h.publish_ns = now_ns();
        }
        sample.send().map_err(|_| SendFailure::Transport)?;
        let _ = self.notifier.notify();
        Ok(())
    }
    fn connect_new_subscribers(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        let _ = self.publisher.update_connections();
    }
    fn relay_publish_stamps(&mut self) {
        self.relay = true;
    }
}

impl<M: Message> PortKind for FixedKind<M> {
    fn type_name(&self) -> String {
        dexflow_schemas::message_type_name::<M>()
    }
    fn is_slice(&self) -> bool {
        false
    }
    fn open_input_ipc(
        &self,
        n: &Node<ipc::Service>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError> {
        open_fixed_input::<_, M>(n, p, queue)
    }
    fn open_input_local(
        &self,
        n: &Node<local::Service>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError> {
        open_fixed_input::<_, M>(n, p, queue)
    }
    fn open_output_ipc(
        &self,
        n: &Node<ipc::Service>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError> {
        open_fixed_output::<_, M>(n, p)
    }
    fn open_output_local(
        &self,
        n: &Node<local::Service>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError> {
        open_fixed_output::<_, M>(n, p)
    }
}

impl<M: SliceMessage> PortKind for SliceKind<M> {
    fn type_name(&self) -> String {
        dexflow_schemas::slice_message_type_name::<M>()
    }
    fn is_slice(&self) -> bool {
        true
    }
    fn open_input_ipc(
        &self,
        n: &Node<ipc::Service>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError> {
        open_slice_input::<_, M>(n, p, queue)
    }
    fn open_input_local(
        &self,
        n: &Node<local::Service>,
        p: &EdgeParams,
        queue: usize,
    ) -> Result<Box<dyn InputPort>, PortError> {
        open_slice_input::<_, M>(n, p, queue)
    }
    fn open_output_ipc(
        &self,
        n: &Node<ipc::Service>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError> {
        open_slice_output::<_, M>(n, p)
    }
    fn open_output_local(
        &self,
        n: &Node<local::Service>,
        p: &EdgeParams,
    ) -> Result<Box<dyn OutputPort>, PortError> {
        open_slice_output::<_, M>(n, p)
    }
}
