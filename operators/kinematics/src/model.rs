//! A kinematic tree built from a URDF: forward kinematics and Jacobians, allocation-free.

use glam::{DQuat, DVec3};

use crate::urdf::{JointType, Urdf};

/// A rigid transform: rotation, then translation (`p' = r * p + t`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Iso {
    /// Rotation.
    pub r: DQuat,
    /// Translation.
    pub t: DVec3,
}

impl Iso {
    /// The identity.
    pub const IDENTITY: Iso = Iso {
        r: DQuat::IDENTITY,
        t: DVec3::ZERO,
    };

    /// From a rotation and a translation.
    pub fn new(r: DQuat, t: DVec3) -> Self {
        Iso { r, t }
    }

    /// A pure translation.
    pub fn from_translation(t: DVec3) -> Self {
        Iso {
            r: DQuat::IDENTITY,
            t,
        }
    }

    /// `self * other`: `other` expressed in `self`'s parent frame.
    #[inline]
    pub fn mul(&self, other: &Iso) -> Iso {
        Iso {
            r: self.r * other.r,
            t: self.t + self.r * other.t,
        }
    }

    /// Maps a point.
    #[inline]
    pub fn point(&self, p: DVec3) -> DVec3 {
        self.r * p + self.t
    }

    /// The inverse.
    pub fn inverse(&self) -> Iso {
        let r = self.r.inverse();
        Iso {
            r,
            t: -(r * self.t),
        }
    }
}

/// Index of a link in a [`Model`].
pub type LinkId = usize;

/// How a link moves relative to its parent.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    Fixed,
    Revolute { q: usize, axis: DVec3 },
    Prismatic { q: usize, axis: DVec3 },
}

#[derive(Debug, Clone)]
struct Link {
    name: String,
    parent: Option<LinkId>,
    /// Joint frame in the parent link's frame.
    origin: Iso,
    motion: Motion,
}

/// What is wrong with a model request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// A joint named in the order is not a movable joint of the URDF.
    #[error("robot `{robot}`: no movable joint named `{name}` (movable joints: {known})")]
    UnknownJoint {
        /// Robot name.
        robot: String,
        /// The name asked for.
        name: String,
        /// The movable joints there are.
        known: String,
    },
    /// The order does not name every movable joint exactly once.
    #[error(
        "robot `{robot}`: the joint order must name each of the {count} movable joints once; {problem}"
    )]
    BadOrder {
        /// Robot name.
        robot: String,
        /// Number of movable joints.
        count: usize,
        /// What is missing or repeated.
        problem: String,
    },
    /// A link cannot be reached from the root.
    #[error("robot `{robot}`: link `{link}` is not connected to the root link `{root}`")]
    Disconnected {
        /// Robot name.
        robot: String,
        /// The unreachable link.
        link: String,
        /// The root link.
        root: String,
    },
    /// A link name that is not in the model.
    #[error("robot `{robot}`: no link named `{name}`")]
    UnknownLink {
        /// Robot name.
        robot: String,
        /// The name asked for.
        name: String,
    },
}

/// A kinematic tree: links in topological order (every parent before its children), movable
/// joints numbered in a chosen order (the order of `q`).
#[derive(Debug, Clone)]
pub struct Model {
    name: String,
    links: Vec<Link>,
    joint_names: Vec<String>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    velocity: Vec<f64>,
    /// For each joint index, the link it moves.
    joint_link: Vec<LinkId>,
    /// For each link, the links from the root to it (root first).
    paths: Vec<Vec<LinkId>>,
}

impl Model {
    /// Builds the tree of `urdf`. `joint_order` numbers the movable joints (it must name each once);
    /// `None` numbers them in document order.
    pub fn from_urdf(urdf: &Urdf, joint_order: Option<&[&str]>) -> Result<Model, ModelError> {
        let robot = urdf.name.clone();
        let movable: Vec<&crate::urdf::UrdfJoint> = urdf
            .joints
            .iter()
            .filter(|j| j.kind != JointType::Fixed)
            .collect();
        let order: Vec<&str> = match joint_order {
            Some(o) => o.to_vec(),
            None => movable.iter().map(|j| j.name.as_str()).collect(),
        };
        for name in &order {
            if !movable.iter().any(|j| j.name == *name) {
                return Err(ModelError::UnknownJoint {
                    robot,
                    name: name.to_string(),
                    known: movable
                        .iter()
                        .map(|j| j.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", "),
                });
            }
        }
        for j in &movable {
            let n = order.iter().filter(|o| **o == j.name).count();
            if n != 1 {
                return Err(ModelError::BadOrder {
                    robot,
                    count: movable.len(),
                    problem: format!("`{}` appears {n} times", j.name),
                });
            }
        }
        let root = urdf
            .links
            .iter()
            .find(|l| !urdf.joints.iter().any(|j| &j.child == *l))
            .cloned()
            .unwrap_or_default();
        // Breadth-first from the root gives a topological order.
        let mut links = vec![Link {
            name: root.clone(),
            parent: None,
            origin: Iso::IDENTITY,
            motion: Motion::Fixed,
        }];
        let mut head = 0;
        while head < links.len() {
            let parent_name = links[head].name.clone();
            for j in urdf.joints.iter().filter(|j| j.parent == parent_name) {
                let motion = match j.kind {
                    JointType::Fixed => Motion::Fixed,
                    JointType::Revolute | JointType::Continuous => Motion::Revolute {
                        q: order.iter().position(|o| *o == j.name).unwrap_or(0),
                        axis: j.axis,
                    },
                    JointType::Prismatic => Motion::Prismatic {
                        q: order.iter().position(|o| *o == j.name).unwrap_or(0),
                        axis: j.axis,
                    },
                };
                links.push(Link {
                    name: j.child.clone(),
                    parent: Some(head),
                    origin: j.origin,
                    motion,
                });
            }
            head += 1;
        }
        if let Some(lost) = urdf
            .links
            .iter()
            .find(|l| !links.iter().any(|k| &k.name == *l))
        {
            return Err(ModelError::Disconnected {
                robot,
                link: lost.clone(),
                root,
            });
        }
        let n = order.len();
        let mut lower = vec![f64::NEG_INFINITY; n];
        let mut upper = vec![f64::INFINITY; n];
        let mut velocity = vec![f64::INFINITY; n];
        let mut joint_link = vec![0; n];
        for (i, name) in order.iter().enumerate() {
            let j = movable
                .iter()
                .find(|j| j.name == *name)
                .expect("checked above");
            if let Some(l) = j.limit {
                velocity[i] = l.velocity;
                if j.kind != JointType::Continuous {
                    lower[i] = l.lower;
                    upper[i] = l.upper;
                }
            }
            joint_link[i] = links
                .iter()
                .position(|k| k.name == j.child)
                .expect("every child is reached");
        }
        let paths = (0..links.len())
            .map(|l| {
                let mut path = vec![l];
                while let Some(p) = links[*path.last().expect("non-empty")].parent {
                    path.push(p);
                }
                path.reverse();
                path
            })
            .collect();
        Ok(Model {
            name: urdf.name.clone(),
            paths,
            links,
            joint_names: order.iter().map(|s| s.to_string()).collect(),
            lower,
            upper,
            velocity,
            joint_link,
        })
    }

    /// Robot name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of movable joints (the length of `q`).
    pub fn dof(&self) -> usize {
        self.joint_names.len()
    }

    /// Number of links (the length of a pose buffer).
    pub fn link_count(&self) -> usize {
        self.links.len()
    }

    /// Joint names in `q` order.
    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }

    /// Lower position limits in `q` order.
    pub fn lower(&self) -> &[f64] {
        &self.lower
    }

    /// Upper position limits in `q` order.
    pub fn upper(&self) -> &[f64] {
        &self.upper
    }

    /// Velocity limits in `q` order.
    pub fn velocity_limits(&self) -> &[f64] {
        &self.velocity
    }

    /// The root link.
    pub fn root(&self) -> LinkId {
        0
    }

    /// Name of a link.
    pub fn link_name(&self, link: LinkId) -> &str {
        &self.links[link].name
    }

    /// A link by name.
    pub fn link(&self, name: &str) -> Result<LinkId, ModelError> {
        self.links
            .iter()
            .position(|l| l.name == name)
            .ok_or_else(|| ModelError::UnknownLink {
                robot: self.name.clone(),
                name: name.to_string(),
            })
    }

    /// The parent of a link (`None` for the root).
    pub fn parent(&self, link: LinkId) -> Option<LinkId> {
        self.links[link].parent
    }

    /// The link moved by joint `j` (its child link).
    pub fn joint_child(&self, j: usize) -> LinkId {
        self.joint_link[j]
    }

    /// The joint that moves `link`, if it is movable.
    pub fn joint_of(&self, link: LinkId) -> Option<usize> {
        match self.links[link].motion {
            Motion::Fixed => None,
            Motion::Revolute { q, .. } | Motion::Prismatic { q, .. } => Some(q),
        }
    }

    /// Whether `q` is inside the limits (with `tol` slack) and finite.
    pub fn within_limits(&self, q: &[f64], tol: f64) -> bool {
        q.iter()
            .zip(self.lower.iter().zip(&self.upper))
            .all(|(v, (lo, hi))| v.is_finite() && *v >= lo - tol && *v <= hi + tol)
    }

    /// Clamps `q` into the limits; a NaN becomes the value in the limits closest to zero.
    pub fn clamp(&self, q: &mut [f64]) {
        for (v, (lo, hi)) in q.iter_mut().zip(self.lower.iter().zip(&self.upper)) {
            if v.is_nan() {
                *v = 0.0;
            }
            *v = v.clamp(*lo, *hi);
        }
    }

    /// Forward kinematics: every link's pose in the root frame, into `poses` (length
    /// [`link_count`](Self::link_count)).
    pub fn fk(&self, q: &[f64], poses: &mut [Iso]) {
        assert_eq!(
            q.len(),
            self.dof(),
            "q has {} values; robot `{}` has {} joints",
            q.len(),
            self.name,
            self.dof()
        );
        assert_eq!(poses.len(), self.links.len(), "pose buffer length");
        for i in 0..self.links.len() {
            self.update_pose(i, q, poses);
        }
    }

    /// Link `i`'s pose from its parent's (already in `poses`) and its joint value.
    #[inline]
    fn update_pose(&self, i: LinkId, q: &[f64], poses: &mut [Iso]) {
        let link = &self.links[i];
        let local = match link.motion {
            Motion::Fixed => link.origin,
            Motion::Revolute { q: k, axis } => link
                .origin
                .mul(&Iso::new(DQuat::from_axis_angle(axis, q[k]), DVec3::ZERO)),
            Motion::Prismatic { q: k, axis } => {
                link.origin.mul(&Iso::from_translation(axis * q[k]))
            }
        };
        poses[i] = match link.parent {
            None => local,
            Some(p) => poses[p].mul(&local),
        };
    }

    /// Forward kinematics of the links from the root to `link` only (the other entries of `poses`
    /// are left as they were): the cheap update when one chain's joints changed.
    pub fn fk_to(&self, q: &[f64], link: LinkId, poses: &mut [Iso]) {
        for &i in &self.paths[link] {
            self.update_pose(i, q, poses);
        }
    }

    /// Forward kinematics into a new vector (convenience for tests and set-up code).
    pub fn fk_vec(&self, q: &[f64]) -> Vec<Iso> {
        let mut poses = vec![Iso::IDENTITY; self.links.len()];
        self.fk(q, &mut poses);
        poses
    }

    /// The Jacobian of a point fixed to `link`, at `point` (root frame), from poses computed by
    /// [`fk`](Self::fk): `jac[k]` is d point / d q_k (zero for joints not on the link's path).
    pub fn point_jacobian(&self, poses: &[Iso], link: LinkId, point: DVec3, jac: &mut [DVec3]) {
        jac.iter_mut().for_each(|c| *c = DVec3::ZERO);
        self.joints_to(poses, link, |k, axis, origin, revolute| {
            jac[k] = if revolute {
                axis.cross(point - origin)
            } else {
                axis
            };
        });
    }

    /// The geometric Jacobian of `link`'s frame at a point `point` (root frame): `lin[k]` the linear
    /// and `ang[k]` the angular velocity per unit joint velocity.
    pub fn frame_jacobian(
        &self,
        poses: &[Iso],
        link: LinkId,
        point: DVec3,
        lin: &mut [DVec3],
        ang: &mut [DVec3],
    ) {
        lin.iter_mut().for_each(|c| *c = DVec3::ZERO);
        ang.iter_mut().for_each(|c| *c = DVec3::ZERO);
        self.joints_to(poses, link, |k, axis, origin, revolute| {
            if revolute {
                lin[k] = axis.cross(point - origin);
                ang[k] = axis;
            } else {
                lin[k] = axis;
            }
        });
    }

    /// Calls `f(joint, axis, origin, revolute)` for every movable joint between the root and
    /// `link`, with its axis and position in the root frame (from `poses`).
    #[inline]
    fn joints_to(&self, poses: &[Iso], link: LinkId, mut f: impl FnMut(usize, DVec3, DVec3, bool)) {
        for &l in &self.paths[link] {
            match self.links[l].motion {
                Motion::Fixed => {}
                Motion::Revolute { q, axis } => f(q, poses[l].r * axis, poses[l].t, true),
                Motion::Prismatic { q, axis } => f(q, poses[l].r * axis, poses[l].t, false),
            }
        }
    }

    /// Whether joint `j` moves `link` (lies on the path from the root to it).
    pub fn moves(&self, j: usize, link: LinkId) -> bool {
        self.paths[link]
            .iter()
            .any(|&l| self.joint_of(l) == Some(j))
    }
}
